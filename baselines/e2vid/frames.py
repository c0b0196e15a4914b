"""Events -> reconstructed frames: windows of a fixed event count, voxel grids, one recurrent step each.

The network may run on a binned sensor (``bin_factor`` f: pixel (x, y) -> (x // f, y // f), the events of a
f x f block summed): a davis240 frame binned by 2 (120 x 90, ~1.95 px/deg) still resolves finer than the
quick preset's 256 x 512 panorama (1.42 px/deg) at a quarter of the network's cost. The binned camera is
``camera.with_size`` (intrinsics scaled about pixel centres).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from baselines.e2vid.voxel import count_windows, normalise_voxel, voxel_grid
from panoscan.errors import PanoScanError

__all__ = ["FrameStack", "auto_bin_factor", "bin_events", "reconstruct_frames"]


@dataclass
class FrameStack:
    """Reconstructed frames of one scene.

    Attributes:
        frames: ``[K, h, w]`` float32 network outputs (not clipped).
        t_us: ``[K]`` int64 time of each frame (its window's last event), strictly increasing.
        camera: the (binned) camera the frames are in.
        events_per_window: events in each window.
        timings: seconds: ``voxelise`` and ``network``.
    """

    frames: np.ndarray
    t_us: np.ndarray
    camera: Any
    events_per_window: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


def auto_bin_factor(width: int, min_width: int = 120) -> int:
    """The largest integer binning that keeps the network's input at least ``min_width`` pixels wide."""
    return max(1, int(width) // int(min_width))


def bin_events(events: np.ndarray, factor: int) -> np.ndarray:
    """A copy of ``events`` with x, y divided by ``factor`` (integer binning)."""
    out = events.copy()
    if factor > 1:
        out["x"] = events["x"] // factor
        out["y"] = events["y"] // factor
    return out


def reconstruct_frames(events: np.ndarray, camera: Any, model: Any, *, events_per_pixel: float = 0.35,
                       max_windows: int | None = 160, bin_factor: int = 1, num_bins: int = 5,
                       normalise_input: bool = False) -> FrameStack:
    """Run the recurrent network over windows of ``events_per_pixel * w * h`` events (E2VID's rule).

    Args:
        events: the scene's events (EVENT_DTYPE, sorted).
        camera: the sensor's camera (panoscan.geometry.Camera).
        model: a torch module ``(voxel, states) -> (image, states)`` (:class:`baselines.e2vid.model.E2VIDNet`).
        events_per_pixel: events per window per (binned) pixel.
        max_windows: at most this many windows (they grow on scenes with more events); None = no limit.
        bin_factor: integer sensor binning before the network.
        num_bins: voxel bins.
        normalise_input: the original E2VID's non-zero voxel normalisation.

    Raises:
        PanoScanError: no events, or a bad parameter.
    """
    import torch

    if events_per_pixel <= 0:
        raise PanoScanError(f"e2vid: events_per_pixel must be > 0, got {events_per_pixel}")
    if bin_factor < 1:
        raise PanoScanError(f"e2vid: bin_factor must be >= 1, got {bin_factor}")
    if len(events) == 0:
        raise PanoScanError("e2vid: the scene has no events to reconstruct frames from")
    h, w = camera.height // bin_factor, camera.width // bin_factor
    if h < 1 or w < 1:
        raise PanoScanError(f"e2vid: bin_factor {bin_factor} leaves no pixels of a {camera.width} x "
                            f"{camera.height} sensor")
    cam = camera.with_size(w, h) if bin_factor > 1 else camera
    ev = bin_events(events, bin_factor)
    keep = (ev["x"] < w) & (ev["y"] < h)  # the last row/column of an odd-sized sensor
    if not keep.all():
        ev = ev[keep]
    bounds = count_windows(len(ev), max(1, int(round(events_per_pixel * w * h))), max_windows)
    timings = {"voxelise": 0.0, "network": 0.0}
    frames = np.empty((len(bounds) - 1, h, w), np.float32)
    states = None
    model.eval()
    with torch.inference_mode():
        for k in range(len(bounds) - 1):
            t0 = time.perf_counter()
            vox = voxel_grid(ev[bounds[k]:bounds[k + 1]], num_bins, h, w)
            if normalise_input:
                vox = normalise_voxel(vox)
            t1 = time.perf_counter()
            img, states = model(torch.from_numpy(vox)[None], states)
            frames[k] = img[0, 0].numpy()
            t2 = time.perf_counter()
            timings["voxelise"] += t1 - t0
            timings["network"] += t2 - t1
    t_end = ev["t"][bounds[1:] - 1].astype(np.int64)
    for i in range(1, len(t_end)):
        if t_end[i] <= t_end[i - 1]:
            t_end[i] = t_end[i - 1] + 1  # windows ending on one microsecond get distinct times
    return FrameStack(frames=frames, t_us=t_end, camera=cam, events_per_window=np.diff(bounds),
                      timings=timings)
