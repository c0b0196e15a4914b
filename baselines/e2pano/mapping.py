"""Spherical event mapping (paper section 3.1): events -> an equirectangular event map with its geometry.

Every event's bearing is undistorted and normalised once per sensor pixel (``Camera.bearings``), rotated by
the front-end's ``R(t)`` at its time, ``V_i = R(t_i) K^-1 [x_i, y_i, 1]^T / |.|``, and accumulated at its
nearest equirectangular pixel (docs/FORMAT.md mapping). Per pixel the map keeps:

- ``polarity``: the sum of the polarities (the paper's "event accumulation map");
- ``count``: the number of events;
- ``motion``: the polarities signed by the direction the seen world point moves in longitude,
  ``p * sign((omega x V) . e_phi)``. A polarity is the sign of ``dL/dt = grad L . (omega x V)``, so this sum
  is proportional to ``dL/dphi`` whatever the sweep direction (a back-and-forth sweep does not cancel);
  summed along longitude it is the log-intensity up to a constant per row (:func:`physics_channel`, a
  beyond-paper input the ablation measures);
- ``V``: the mean of the events' unit vectors, renormalised; the unit vector of the pixel centre where no
  event fell (the paper's geometry channel: taken from the mapping, not recomputed from the pixel index).

Rotations come per batch of ``batch`` consecutive events (slerped at the batch's mid time, as
:func:`panoscan.geometry.event_map` does), so a chunked stream gives the same map as one call when every
chunk starts a batch. The optional regional density control (EROAM-style) caps the events of every angular
bin at ``capacity * cos(latitude)``, dropping the excess uniformly in time (two passes over the stream).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["MappingConfig", "SphericalMap", "batch_motion", "map_chunk", "map_stream", "finalize",
           "density_ratio", "physics_channel", "event_image", "pixel_dirs"]


@dataclass(frozen=True)
class MappingConfig:
    """Parameters of the spherical mapping.

    Attributes:
        height: map rows (columns are ``2 * height``).
        batch: consecutive events sharing one rotation.
        density_control: cap the events per angular bin (regional density control).
        density_bin_deg: the angular bins' size at the equator (degrees).
        density_capacity: events kept per equatorial bin (``capacity * cos(lat)`` elsewhere).
        chunk: events read per step (bounds memory); rounded up to a multiple of ``batch``.
    """

    height: int = 128
    batch: int = 100
    density_control: bool = False
    density_bin_deg: float = 1.0
    density_capacity: int = 4000
    chunk: int = 2_000_000

    def __post_init__(self) -> None:
        if int(self.height) < 4:
            raise PanoScanError(f"e2pano mapping: height must be >= 4, got {self.height}")
        if int(self.batch) < 1 or int(self.chunk) < 1:
            raise PanoScanError(f"e2pano mapping: batch and chunk must be >= 1, got {self.batch}, {self.chunk}")
        if not 0.05 <= float(self.density_bin_deg) <= 30:
            raise PanoScanError(f"e2pano mapping: density_bin_deg must be in [0.05, 30], got {self.density_bin_deg}")
        if int(self.density_capacity) < 1:
            raise PanoScanError(f"e2pano mapping: density_capacity must be >= 1, got {self.density_capacity}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the map."""
        return int(self.height), 2 * int(self.height)

    @property
    def chunk_events(self) -> int:
        """The chunk size, a multiple of the batch (so every chunk starts a batch)."""
        b = int(self.batch)
        return max(1, -(-int(self.chunk) // b)) * b


@dataclass(frozen=True)
class SphericalMap:
    """The accumulated map of one scene (all float32, H x W; ``V`` is 3 x H x W unit vectors).

    Attributes:
        polarity: sum of polarities per pixel.
        count: events per pixel.
        motion: motion-signed polarity sum per pixel (see the module docstring).
        V: the geometry channel.
        n_events: events read.
        n_mapped: events accumulated (fewer than ``n_events`` under density control).
    """

    polarity: np.ndarray
    count: np.ndarray
    motion: np.ndarray
    V: np.ndarray
    n_events: int
    n_mapped: int

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.polarity.shape  # type: ignore[return-value]


def pixel_dirs(H: int, W: int) -> np.ndarray:
    """Unit vectors ``3 x H x W`` (float32) of the pixel centres (docs/FORMAT.md)."""
    from panoscan.geometry import equirect_grid_dirs

    return np.ascontiguousarray(np.moveaxis(equirect_grid_dirs(H, W), -1, 0), dtype=np.float32)


def batch_motion(t: np.ndarray, traj_t_us: np.ndarray, traj_q: np.ndarray, batch: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices ``[B, 3, 3]`` and world angular velocities ``[B, 3]`` (rad/s) per event batch.

    Batch b holds events ``[b * batch, (b + 1) * batch)``; both are evaluated at its mid time.
    """
    from panoscan.geometry import angular_velocity, interpolate_quats, quat_to_matrix

    t = np.asarray(t)
    n = t.shape[0]
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    mid = 0.5 * (t[starts].astype(np.float64) + t[ends].astype(np.float64))
    traj_t_us = np.asarray(traj_t_us)
    R = quat_to_matrix(interpolate_quats(traj_t_us, np.asarray(traj_q, dtype=np.float64), mid))
    if traj_t_us.shape[0] >= 2:
        w = angular_velocity(traj_t_us, traj_q, frame="world")
        tf = traj_t_us.astype(np.float64)
        omega = np.stack([np.interp(mid, tf, w[:, k]) for k in range(3)], axis=-1)
    else:
        omega = np.zeros((len(mid), 3))
    return np.ascontiguousarray(R), np.ascontiguousarray(omega)


def _check_events(events: np.ndarray, camera: Any) -> None:
    names = getattr(events.dtype, "names", None) or ()
    if not {"x", "y", "t", "p"} <= set(names):
        raise PanoScanError(f"e2pano mapping needs event fields x, y, t, p, got {names}")
    if len(events) and (int(events["x"].max()) >= camera.width or int(events["y"].max()) >= camera.height):
        raise PanoScanError(f"event coordinates outside the {camera.width} x {camera.height} sensor")


def _flat_bearings(camera: Any) -> np.ndarray:
    return np.ascontiguousarray(camera.bearings().reshape(-1, 3), dtype=np.float64)


def map_chunk(events: np.ndarray, camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int, *,
              batch: int = 100, keep: np.ndarray | None = None, threads: int | None = None) -> np.ndarray:
    """Per-pixel sums ``[6, H, W]`` (float64) of one chunk of events: polarity, count, motion, Vx, Vy, Vz.

    Args:
        events: EVENT_DTYPE array sorted by time; its first event starts a rotation batch.
        camera: the sensor's :class:`panoscan.geometry.Camera`.
        traj_t_us: trajectory times (int64 us).
        traj_q: camera-to-world quaternions ``[N, 4]``.
        H: map rows.
        W: map columns.
        batch: events per rotation.
        keep: optional bool mask of the events to accumulate.
        threads: slices processed in parallel (default: numba's thread count).
    """
    import numba

    from baselines.e2pano._kernels import map_events

    _check_events(events, camera)
    n = len(events)
    if n == 0:
        return np.zeros((6, H, W))
    R, omega = batch_motion(events["t"], traj_t_us, traj_q, batch)
    use_keep = keep is not None
    kp = np.ascontiguousarray(keep, dtype=np.bool_) if use_keep else np.ones(1, dtype=np.bool_)
    if use_keep and kp.shape[0] != n:
        raise PanoScanError(f"keep has {kp.shape[0]} entries for {n} events")
    slices = int(threads) if threads else numba.get_num_threads()
    acc = map_events(_flat_bearings(camera), int(camera.width), np.ascontiguousarray(events["x"]),
                     np.ascontiguousarray(events["y"]), np.ascontiguousarray(events["p"]), R, omega,
                     int(batch), int(H), int(W), slices, kp, use_keep)
    return np.ascontiguousarray(acc.T).reshape(6, H, W)


def _bins(events: np.ndarray, camera: Any, traj: tuple[np.ndarray, np.ndarray], cfg: MappingConfig
          ) -> tuple[np.ndarray, int, int]:
    from baselines.e2pano._kernels import event_bins

    n_lat = max(1, int(round(180.0 / cfg.density_bin_deg)))
    n_lon = 2 * n_lat
    R, _ = batch_motion(events["t"], traj[0], traj[1], cfg.batch)
    b = event_bins(_flat_bearings(camera), int(camera.width), np.ascontiguousarray(events["x"]),
                   np.ascontiguousarray(events["y"]), R, int(cfg.batch), n_lat, n_lon)
    return b, n_lat, n_lon


def density_ratio(counts: np.ndarray, n_lat: int, n_lon: int, capacity: float) -> np.ndarray:
    """Fraction of the events kept per angular bin: ``min(1, capacity * cos(lat) / count)``.

    Args:
        counts: events per bin (``n_lat * n_lon``, latitude-major).
        n_lat: latitude bins.
        n_lon: longitude bins.
        capacity: events kept in an equatorial bin.
    """
    lat = (np.arange(n_lat) + 0.5) / n_lat * math.pi - 0.5 * math.pi
    cap = np.repeat(np.maximum(capacity * np.cos(lat), 1.0), n_lon)
    counts = np.asarray(counts, dtype=np.float64)
    return np.where(counts > cap, cap / np.maximum(counts, 1.0), 1.0)


def _keep_mask(bins: np.ndarray, ratio: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Keep event c of its bin when ``floor((c + 1) r) > floor(c r)`` (uniform in time); updates ``seen``."""
    order = np.argsort(bins, kind="stable")
    sb = bins[order]
    first = np.searchsorted(sb, sb, side="left")
    c = (np.arange(len(sb)) - first + seen[sb]).astype(np.float64)
    r = ratio[sb]
    keep_sorted = np.floor((c + 1) * r) > np.floor(c * r)
    keep = np.empty(len(bins), dtype=bool)
    keep[order] = keep_sorted
    np.add.at(seen, bins, 1)
    return keep


def map_stream(chunks: Iterable[np.ndarray] | Any, camera: Any, traj: tuple[np.ndarray, np.ndarray],
               cfg: MappingConfig, *, threads: int | None = None) -> np.ndarray:
    """Per-pixel sums ``[6, H, W]`` of a whole event stream (chunks in time order, each starting a batch).

    Args:
        chunks: an iterable of event chunks, or (for density control, which needs two passes) a zero-argument
            callable returning a fresh iterator of them.
        camera: the sensor's camera.
        traj: ``(t_us, q)`` of the front-end.
        cfg: the mapping configuration.
        threads: parallel slices per chunk.
    """
    H, W = cfg.shape
    total = np.zeros((6, H, W))
    if not cfg.density_control:
        source: Iterator[np.ndarray] = iter(chunks() if callable(chunks) else chunks)
        for ev in source:
            total += map_chunk(ev, camera, traj[0], traj[1], H, W, batch=cfg.batch, threads=threads)
        return total
    if not callable(chunks):
        chunks = list(chunks)
        data = chunks
        chunks = lambda: iter(data)  # noqa: E731 - two passes over an in-memory list
    counts = None
    n_lat = n_lon = 0
    for ev in chunks():
        b, n_lat, n_lon = _bins(ev, camera, traj, cfg)
        c = np.bincount(b, minlength=n_lat * n_lon)
        counts = c if counts is None else counts + c
    if counts is None:
        return total
    ratio = density_ratio(counts, n_lat, n_lon, float(cfg.density_capacity))
    seen = np.zeros(n_lat * n_lon, dtype=np.int64)
    for ev in chunks():
        b, _, _ = _bins(ev, camera, traj, cfg)
        keep = _keep_mask(b, ratio, seen)
        total += map_chunk(ev, camera, traj[0], traj[1], H, W, batch=cfg.batch, keep=keep, threads=threads)
    return total


def finalize(sums: np.ndarray, n_events: int) -> SphericalMap:
    """The :class:`SphericalMap` of accumulated sums (``V`` = normalised mean, the pixel centre where empty)."""
    sums = np.asarray(sums, dtype=np.float64)
    if sums.ndim != 3 or sums.shape[0] != 6:
        raise PanoScanError(f"sums must be 6 x H x W, got shape {sums.shape}")
    H, W = sums.shape[1:]
    v = sums[3:6]
    norm = np.sqrt((v * v).sum(axis=0))
    centre = pixel_dirs(H, W).astype(np.float64)
    ok = (sums[1] > 0) & (norm > 0)
    V = np.where(ok[None], v / np.where(ok, norm, 1.0)[None], centre)
    return SphericalMap(polarity=sums[0].astype(np.float32), count=sums[1].astype(np.float32),
                        motion=sums[2].astype(np.float32), V=V.astype(np.float32),
                        n_events=int(n_events), n_mapped=int(round(float(sums[1].sum()))))


def _robust_scale(x: np.ndarray, sel: np.ndarray, percentile: float = 99.0) -> float:
    vals = np.abs(x[sel])
    vals = vals[vals > 0]
    return float(np.percentile(vals, percentile)) if vals.size else 0.0


def event_image(polarity: np.ndarray, percentile: float = 99.0) -> np.ndarray:
    """The normalised event image ``I_event`` in [0, 1]: ``0.5 + 0.5 P / p99(|P|)`` clipped (no event = 0.5)."""
    p = np.asarray(polarity, dtype=np.float64)
    s = _robust_scale(p, np.ones(p.shape, bool), percentile)
    if s <= 0:
        return np.full(p.shape, 0.5, dtype=np.float32)
    return np.clip(0.5 + 0.5 * p / s, 0.0, 1.0).astype(np.float32)


def physics_channel(motion: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Motion-signed polarities summed along longitude (log intensity up to a per-row constant), scaled.

    The running sum starts at the column with the fewest events (the seam of the scan: outside a partial
    sweep nothing is added) and goes in +phi; the result is divided by the 99th percentile of its magnitude
    over the pixels with events and clipped to [-1, 1].
    """
    m = np.asarray(motion, dtype=np.float64)
    c = np.asarray(count, dtype=np.float64)
    start = int(np.argmin(c.sum(axis=0)))
    rolled = np.roll(m, -start, axis=1)
    cum = np.roll(np.cumsum(rolled, axis=1), start, axis=1)
    s = _robust_scale(cum, c > 0)
    if s <= 0:
        return np.zeros(m.shape, dtype=np.float32)
    return np.clip(cum / s, -1.0, 1.0).astype(np.float32)
