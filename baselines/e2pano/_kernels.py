"""Numba kernels of the spherical event mapping (imported lazily: numba is heavy).

One pass over the events does everything the mapping needs: rotate the pixel's undistorted bearing by the
batch's rotation, find its equirectangular pixel with a polynomial ``atan`` (max error 1e-5 rad, i.e. 0.002
of a pixel at W = 1024: libm's scalar atan2/asin would cost most of the budget), and add the event to four
per-pixel sums: polarity, count, motion-signed polarity and the bearing itself. The events are split into
one contiguous slice per thread, each with its own accumulator (no atomics), summed at the end.
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: Number of accumulated channels: polarity sum, count, motion-signed polarity sum, Vx, Vy, Vz sums.
N_SUMS = 6

_HALF_PI = 0.5 * math.pi


@numba.njit(cache=True, inline="always")
def _atan_unit(r: float) -> float:  # pragma: no cover - compiled
    """atan(r) for |r| <= 1 (odd minimax polynomial, |error| < 1e-5 rad)."""
    s = r * r
    return r * (0.99997726 + s * (-0.33262347 + s * (0.19354346 + s * (-0.11643287
                + s * (0.05265332 + s * (-0.01172120))))))


@numba.njit(cache=True, inline="always")
def fast_atan2(y: float, x: float) -> float:  # pragma: no cover - compiled
    """atan2(y, x) in (-pi, pi] from :func:`_atan_unit` (|error| < 1e-5 rad; atan2(0, 0) = 0)."""
    ax = abs(x)
    ay = abs(y)
    if ax == 0.0 and ay == 0.0:
        return 0.0
    if ay <= ax:
        a = _atan_unit(ay / ax)
    else:
        a = _HALF_PI - _atan_unit(ax / ay)
    if x < 0.0:
        a = math.pi - a
    if y < 0.0:
        a = -a
    return a


@numba.njit(cache=True, nogil=True)
def _map_slice(bear: np.ndarray, sensor_w: int, x: np.ndarray, y: np.ndarray, p: np.ndarray, R: np.ndarray,
               omega: np.ndarray, batch: int, H: int, W: int, k0: int, k1: int, acc: np.ndarray,
               keep: np.ndarray, use_keep: bool) -> None:  # pragma: no cover - compiled
    su = W / (2.0 * math.pi)
    sv = H / math.pi
    for k in range(k0, k1):
        if use_keep and not keep[k]:
            continue
        b = k // batch
        i = int(y[k]) * sensor_w + int(x[k])
        bx, by, bz = bear[i, 0], bear[i, 1], bear[i, 2]
        dx = R[b, 0, 0] * bx + R[b, 0, 1] * by + R[b, 0, 2] * bz
        dy = R[b, 1, 0] * bx + R[b, 1, 1] * by + R[b, 1, 2] * bz
        dz = R[b, 2, 0] * bx + R[b, 2, 1] * by + R[b, 2, 2] * bz
        rho = math.sqrt(dx * dx + dz * dz)
        phi = fast_atan2(dx, dz)
        theta = fast_atan2(dy, rho)
        col = int(math.floor((phi * su) + 0.5 * W))
        row = int(math.floor((theta * sv) + 0.5 * H))
        if col >= W:
            col -= W
        elif col < 0:
            col += W
        if row >= H:
            row = H - 1
        elif row < 0:
            row = 0
        pix = row * W + col
        pk = float(p[k])
        # motion sign: the direction the seen world point moves in longitude, sign((omega x d) . e_phi)
        ox, oy, oz = omega[b, 0], omega[b, 1], omega[b, 2]
        fx = oy * dz - oz * dy
        fz = ox * dy - oy * dx
        flow = fx * dz - fz * dx  # (omega x d) . (dz, 0, -dx) * rho
        sgn = 1.0 if flow > 0.0 else (-1.0 if flow < 0.0 else 0.0)
        acc[pix, 0] += pk
        acc[pix, 1] += 1.0
        acc[pix, 2] += pk * sgn
        acc[pix, 3] += dx
        acc[pix, 4] += dy
        acc[pix, 5] += dz


@numba.njit(cache=True, parallel=True, nogil=True)
def map_events(bear: np.ndarray, sensor_w: int, x: np.ndarray, y: np.ndarray, p: np.ndarray, R: np.ndarray,
               omega: np.ndarray, batch: int, H: int, W: int, n_slices: int, keep: np.ndarray,
               use_keep: bool) -> np.ndarray:  # pragma: no cover - compiled
    """Per-pixel sums ``[H * W, N_SUMS]`` (float64, pixel-major: one cache line per event) of the events (see the module docstring).

    Event k uses rotation ``R[k // batch]`` and world angular velocity ``omega[k // batch]``; ``keep``
    (when ``use_keep``) drops events (the regional density control).
    """
    n = x.shape[0]
    n_slices = max(1, min(n_slices, n // 4096 + 1))
    accs = np.zeros((n_slices, H * W, N_SUMS))
    step = (n + n_slices - 1) // n_slices
    for s in numba.prange(n_slices):
        k0 = s * step
        k1 = min(n, k0 + step)
        _map_slice(bear, sensor_w, x, y, p, R, omega, batch, H, W, k0, k1, accs[s], keep, use_keep)
    out = accs[0]
    for s in range(1, n_slices):
        out += accs[s]
    return out


@numba.njit(cache=True, nogil=True)
def density_keep(bins: np.ndarray, capacity: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Keep at most ``capacity[b]`` events of every bin, spread evenly over the bin's events in time order.

    Two passes: count the events of every bin, then keep event number c of a bin of n events when
    ``floor((c + 1) r) > floor(c r)`` with ``r = min(1, capacity / n)`` (deterministic, uniform in time).
    """
    nb = capacity.shape[0]
    count = np.zeros(nb, dtype=np.int64)
    for k in range(bins.shape[0]):
        count[bins[k]] += 1
    ratio = np.ones(nb)
    for b in range(nb):
        if count[b] > capacity[b]:
            ratio[b] = capacity[b] / count[b]
    seen = np.zeros(nb, dtype=np.int64)
    keep = np.zeros(bins.shape[0], dtype=np.bool_)
    for k in range(bins.shape[0]):
        b = bins[k]
        c = seen[b]
        r = ratio[b]
        keep[k] = math.floor((c + 1) * r) > math.floor(c * r)
        seen[b] = c + 1
    return keep


@numba.njit(cache=True, nogil=True)
def event_bins(bear: np.ndarray, sensor_w: int, x: np.ndarray, y: np.ndarray, R: np.ndarray, batch: int,
               n_lat: int, n_lon: int) -> np.ndarray:  # pragma: no cover - compiled
    """The angular bin (lat-major, ``n_lat x n_lon`` over the sphere) of every event's world direction."""
    n = x.shape[0]
    out = np.empty(n, dtype=np.int64)
    for k in range(n):
        b = k // batch
        i = int(y[k]) * sensor_w + int(x[k])
        bx, by, bz = bear[i, 0], bear[i, 1], bear[i, 2]
        dx = R[b, 0, 0] * bx + R[b, 0, 1] * by + R[b, 0, 2] * bz
        dy = R[b, 1, 0] * bx + R[b, 1, 1] * by + R[b, 1, 2] * bz
        dz = R[b, 2, 0] * bx + R[b, 2, 1] * by + R[b, 2, 2] * bz
        phi = fast_atan2(dx, dz)
        theta = fast_atan2(dy, math.sqrt(dx * dx + dz * dz))
        j = int((phi / (2.0 * math.pi) + 0.5) * n_lon)
        i2 = int((theta / math.pi + 0.5) * n_lat)
        j = min(max(j, 0), n_lon - 1)
        i2 = min(max(i2, 0), n_lat - 1)
        out[k] = i2 * n_lon + j
    return out
