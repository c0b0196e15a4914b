"""Event images and the small 8-bit PNGs the harness stores for the leaderboard's qualitative grid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["normalise_event_map", "accumulate_events", "to_u8", "write_png", "read_png"]


def normalise_event_map(emap: np.ndarray, percentile: float = 99.0, *, signed: bool = False) -> np.ndarray:
    """Map an accumulated event map to float32 [0, 1].

    Unsigned (counts): ``clip(E / P, 0, 1)`` where ``P`` is the ``percentile`` of ``E`` over the pixels
    that received any event, so large empty areas do not drag the scale down and a few hot pixels do not
    blow it up. Signed (polarity sums): ``clip(0.5 + 0.5 E / P, 0, 1)`` with ``P`` the percentile of
    ``|E|`` over non-zero pixels, so no change is mid-grey. A map without events gives zeros (unsigned) or
    0.5 (signed).

    Raises:
        PanoScanError: ``percentile`` outside (0, 100].
    """
    if not 0 < percentile <= 100:
        raise PanoScanError(f"percentile must be in (0, 100], got {percentile}")
    e = np.asarray(emap, dtype=np.float64)
    mag = np.abs(e) if signed else np.clip(e, 0, None)
    nz = mag[mag > 0]
    scale = float(np.percentile(nz, percentile)) if nz.size else 0.0
    if scale <= 0:
        return np.full(e.shape, 0.5 if signed else 0.0, dtype=np.float32)
    out = 0.5 + 0.5 * e / scale if signed else mag / scale
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def accumulate_events(scene_file: Any, shape: tuple[int, int], *, signed: bool = False, bilinear: bool = True,
                      batch: int = 100, chunk: int = 1_000_000,
                      trajectory: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The event map of a whole scene on the panorama with the ground-truth (or given) trajectory.

    Streams the events in chunks (bounded memory) through :func:`panoscan.geometry.event_map`.

    Args:
        scene_file: anything with ``camera``, ``iter_events(chunk)`` and (unless ``trajectory`` is given)
            ``trajectory`` — a :class:`panoscan.format.Scene` or a :class:`benchmark.Scene`.
        shape: (H, W) of the panorama.
        signed: sum polarities instead of counting events.
        bilinear: bilinear voting (else nearest pixel).
        batch: events per rotation (see ``event_map``).
        chunk: events read per step.
        trajectory: ``(t_us, q)`` to use instead of the scene's.

    Returns:
        float64 (H, W) map.
    """
    from panoscan.geometry import event_map

    h, w = int(shape[0]), int(shape[1])
    t_us, q = trajectory if trajectory is not None else scene_file.trajectory
    camera = scene_file.camera
    total = np.zeros((h, w), dtype=np.float64)
    for ev in scene_file.iter_events(chunk):
        if len(ev):
            total += event_map(ev, camera, t_us, q, h, w, signed=signed, bilinear=bilinear, batch=batch)
    return total


def to_u8(luma: np.ndarray) -> np.ndarray:
    """Convert float luma in [0, 1] to uint8 (rounded)."""
    return np.clip(np.asarray(luma, dtype=np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an 8-bit PNG (grey H x W, or H x W x 3 RGB), atomically (temporary name, then rename)."""
    import os

    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = image if image.dtype == np.uint8 else to_u8(image)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise PanoScanError(f"{path}: could not encode PNG of shape {img.shape}")
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)
    return path


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG as uint8 grey (H x W) or RGB (H x W x 3).

    Raises:
        PanoScanError: the file is missing or not an image.
    """
    import cv2

    path = Path(path)
    data = np.frombuffer(path.read_bytes(), dtype=np.uint8) if path.is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data is not None else None
    if img is None:
        raise PanoScanError(f"{path}: not a readable PNG")
    if img.ndim == 3:
        img = img[..., :3][..., ::-1]
    return np.ascontiguousarray(img)
