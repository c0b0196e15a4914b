"""Numba kernels for the hot loops of :mod:`panoscan.geometry.sphere` (imported lazily: numba is heavy).

Trigonometry stays in numpy (vectorised libm is several times faster than numba's scalar atan2); the
kernels do the scatter-add, which numpy can only do through several ``bincount`` passes.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def splat(acc: np.ndarray, u: np.ndarray, v: np.ndarray, w: np.ndarray, use_w: bool, bilinear: bool,
          H: int, W: int) -> None:  # pragma: no cover - compiled
    """Add votes at continuous pixel-index coordinates (u, v) to the flat H x W map ``acc`` (in place).

    Columns wrap; rows outside [0, H) are dropped. ``w`` is ignored unless ``use_w``.
    """
    n = u.shape[0]
    for k in range(n):
        wk = w[k] if use_w else 1.0
        if bilinear:
            x0 = math.floor(u[k])
            y0 = math.floor(v[k])
            fx = u[k] - x0
            fy = v[k] - y0
            j0 = int(x0) % W
            j1 = j0 + 1
            if j1 == W:
                j1 = 0
            i0 = int(y0)
            if i0 >= 0 and i0 < H:
                acc[i0 * W + j0] += wk * (1.0 - fx) * (1.0 - fy)
                acc[i0 * W + j1] += wk * fx * (1.0 - fy)
            if i0 + 1 >= 0 and i0 + 1 < H:
                acc[(i0 + 1) * W + j0] += wk * (1.0 - fx) * fy
                acc[(i0 + 1) * W + j1] += wk * fx * fy
        else:
            j = int(math.floor(u[k] + 0.5)) % W
            i = int(math.floor(v[k] + 0.5))
            if i >= 0 and i < H:
                acc[i * W + j] += wk


@numba.njit(cache=True, nogil=True)
def rotate_bearings(bear: np.ndarray, sensor_w: int, x: np.ndarray, y: np.ndarray, R: np.ndarray, batch: int,
                    out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out[k] = R[k // batch] @ bear[y[k] * sensor_w + x[k]]`` for every event k."""
    for k in range(x.shape[0]):
        b = k // batch
        i = int(y[k]) * sensor_w + int(x[k])
        bx, by, bz = bear[i, 0], bear[i, 1], bear[i, 2]
        out[k, 0] = R[b, 0, 0] * bx + R[b, 0, 1] * by + R[b, 0, 2] * bz
        out[k, 1] = R[b, 1, 0] * bx + R[b, 1, 1] * by + R[b, 1, 2] * bz
        out[k, 2] = R[b, 2, 0] * bx + R[b, 2, 1] * by + R[b, 2, 2] * bz
