"""Event voxel grids and event windows (pure numpy): the network's input.

A voxel grid of ``B`` bins spreads each event's polarity over the two temporal bins nearest to its
normalised time ``tau = (B - 1) (t - t_first) / (t_last - t_first)`` (bilinear in time, E2VID's
representation): an event at ``tau`` adds ``p (1 - |tau - b|)`` to bins ``b`` with ``|tau - b| < 1``. The
window's first and last event times set the normalisation, so a window of a fixed event count has the same
temporal layout whatever its duration. Raw voxels (E2VID+): no normalisation; the original E2VID's
non-zero mean/std normalisation is :func:`normalise_voxel`.
"""

from __future__ import annotations

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["voxel_grid", "normalise_voxel", "count_windows", "time_windows"]


def voxel_grid(events: np.ndarray, num_bins: int, height: int, width: int) -> np.ndarray:
    """The ``[num_bins, height, width]`` float32 voxel grid of a window of events.

    Args:
        events: structured array with fields x, y, t, p (EVENT_DTYPE), sorted by t.
        num_bins: temporal bins B (>= 1).
        height: the sensor's rows; events outside are refused.
        width: the sensor's columns.

    Returns:
        A new float32 array; zeros for an empty window. With one bin every event adds its polarity.

    Raises:
        PanoScanError: ``num_bins`` < 1, a non-positive size, or an event outside the sensor.
    """
    if int(num_bins) < 1:
        raise PanoScanError(f"voxel grid: num_bins must be >= 1, got {num_bins}")
    if int(height) < 1 or int(width) < 1:
        raise PanoScanError(f"voxel grid: height and width must be >= 1, got {height} x {width}")
    b, h, w = int(num_bins), int(height), int(width)
    n = len(events)
    if n == 0:
        return np.zeros((b, h, w), np.float32)
    x = events["x"].astype(np.int64)
    y = events["y"].astype(np.int64)
    if x.max() >= w or y.max() >= h:
        raise PanoScanError(f"voxel grid: events reach x={int(x.max())}, y={int(y.max())} outside the "
                            f"{w} x {h} sensor")
    p = events["p"].astype(np.float64)
    t = events["t"].astype(np.int64)
    span = float(t[-1] - t[0])
    if b == 1:
        return np.bincount(y * w + x, weights=p, minlength=h * w).reshape(1, h, w).astype(np.float32)
    tau = (b - 1) * (t - t[0]) / (span if span > 0 else 1.0)
    lo = np.floor(tau).astype(np.int64)
    frac = tau - lo
    pix = y * w + x
    out = np.zeros(b * h * w, np.float64)
    keep = lo < b
    out += np.bincount(lo[keep] * h * w + pix[keep], weights=p[keep] * (1.0 - frac[keep]), minlength=b * h * w)
    keep = lo + 1 < b
    out += np.bincount((lo[keep] + 1) * h * w + pix[keep], weights=p[keep] * frac[keep], minlength=b * h * w)
    return out.reshape(b, h, w).astype(np.float32)


def normalise_voxel(voxel: np.ndarray) -> np.ndarray:
    """The original E2VID's input normalisation: non-zero voxels to zero mean, unit std (a new array)."""
    v = np.asarray(voxel, dtype=np.float32)
    nz = v != 0
    if not nz.any():
        return v.copy()
    mean, std = float(v[nz].mean()), float(v[nz].std())
    out = v.copy()
    out[nz] = (v[nz] - mean) / (std if std > 0 else 1.0)
    return out


def count_windows(n_events: int, per_window: int, max_windows: int | None = None) -> np.ndarray:
    """Event-index bounds ``[K + 1]`` of windows of ``per_window`` events (the last one takes the rest).

    With ``max_windows``, the windows grow (``ceil(n / max_windows)`` events each) so there are at most that
    many: the network's cost stays bounded on scenes with many events.

    Raises:
        PanoScanError: ``per_window`` < 1 or ``max_windows`` < 1.
    """
    if int(per_window) < 1:
        raise PanoScanError(f"event windows: per_window must be >= 1, got {per_window}")
    if max_windows is not None and int(max_windows) < 1:
        raise PanoScanError(f"event windows: max_windows must be >= 1, got {max_windows}")
    n = int(n_events)
    size = int(per_window)
    if max_windows is not None:
        size = max(size, -(-n // int(max_windows)))
    k = max(1, -(-n // size)) if n else 0
    bounds = np.minimum(np.arange(k + 1, dtype=np.int64) * size, n)
    if k and bounds[-2] >= n:
        bounds = bounds[:-1]
    return bounds


def time_windows(t_us: np.ndarray, bounds_us: np.ndarray) -> np.ndarray:
    """Event-index bounds of the windows ``[bounds_us[k], bounds_us[k+1])`` in sorted times ``t_us``."""
    return np.searchsorted(np.asarray(t_us), np.asarray(bounds_us, dtype=np.int64), side="left").astype(np.int64)
