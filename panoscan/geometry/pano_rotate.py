"""Rotating an equirectangular panorama on the sphere (the docs/FORMAT.md mapping).

``rotate_pano(I, R)`` returns ``I'`` with ``I'(d) = I(R^T d)`` for every pixel-centre direction ``d``: the
content a camera saw in direction ``R^T d`` moves to direction ``d``. It is what re-expresses a panorama
built in one world frame in another one: when ``d_a = R d_b`` maps frame b's directions to frame a's, a
panorama ``I_a`` in frame a becomes ``rotate_pano(I_a, R.T)`` in frame b.

Sampling is a spline of the requested order (0 nearest, 1 bilinear, 3 cubic) on the source grid, which
wraps in longitude (u) and repeats its first / last row beyond the poles (latitude is clamped, as no pixel
lies beyond +-90 degrees). :func:`rotate_mask` resamples a validity mask conservatively.
"""

from __future__ import annotations

import math

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["rotate_pano", "rotate_mask"]

#: Padding (pixels) on each side of the source grid: enough for a cubic spline's support.
_PAD = 4
#: Largest deviation of ``R^T R`` from the identity (and of ``det R`` from 1) accepted as a rotation.
_ROT_TOL = 1e-6


def _check_rotation(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise PanoScanError(f"rotation must be a finite 3 x 3 matrix, got shape {R.shape}")
    if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or abs(np.linalg.det(R) - 1.0) > _ROT_TOL:
        raise PanoScanError("rotation must be orthonormal with determinant +1 (a proper rotation), "
                            f"got det {np.linalg.det(R):.6g}")
    return R


def _source_coords(H: int, W: int, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous source (row, col) index coordinates (pixel centres at integers) of ``R^T d``."""
    theta = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 2 * math.pi
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    d = np.stack([ct * np.sin(phi)[None], np.broadcast_to(st, (H, W)), ct * np.cos(phi)[None]], axis=-1)
    ds = d @ R  # rows: R^T d
    u = (np.arctan2(ds[..., 0], ds[..., 2]) / (2 * math.pi) + 0.5) * W - 0.5
    v = (np.arcsin(np.clip(ds[..., 1], -1.0, 1.0)) / math.pi + 0.5) * H - 0.5
    return v, u


def rotate_pano(image: np.ndarray, R: np.ndarray, *, order: int = 1) -> np.ndarray:
    """The panorama rotated by ``R``: ``I'(d) = I(R^T d)`` (a new array; the input is not touched).

    Args:
        image: H x W equirectangular image (any real dtype; bool and integers are sampled as float64).
        R: 3 x 3 rotation matrix (world-frame rotation, docs/FORMAT.md directions).
        order: spline order, 0 (nearest), 1 (bilinear, the default) to 5 (3 = cubic).

    Returns:
        H x W array, the input's float dtype (float64 for non-float input). Identity ``R`` returns the
        input's values (copied). Cubic and higher orders may overshoot the input's range.

    Raises:
        PanoScanError: ``image`` is not a non-empty 2-D real array, ``R`` is not a rotation, or ``order``
            is not an integer in 0..5.
    """
    from scipy.ndimage import map_coordinates

    I = np.asarray(image)
    if I.ndim != 2 or I.size == 0:
        raise PanoScanError(f"rotate_pano needs a non-empty H x W panorama, got shape {I.shape}")
    if not (np.issubdtype(I.dtype, np.floating) or np.issubdtype(I.dtype, np.integer) or I.dtype == bool):
        raise PanoScanError(f"rotate_pano needs a real-valued panorama, got dtype {I.dtype}")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 0 <= int(order) <= 5:
        raise PanoScanError(f"rotate_pano order must be an integer in 0..5 (0 nearest, 1 bilinear, 3 cubic), "
                            f"got {order!r}")
    R = _check_rotation(R)
    if not np.issubdtype(I.dtype, np.floating):
        I = I.astype(np.float64)
    H, W = I.shape
    if np.array_equal(R, np.eye(3)):
        return I.copy()
    v, u = _source_coords(H, W, R)
    Ip = np.pad(I, ((_PAD, _PAD), (_PAD, _PAD)), mode="wrap")  # wraps in u ...
    Ip[:_PAD] = Ip[_PAD:_PAD + 1]  # ... but repeats the first / last row beyond the poles
    Ip[-_PAD:] = Ip[-_PAD - 1:-_PAD]
    return map_coordinates(Ip, [v + _PAD, u + _PAD], order=int(order), mode="nearest")


def rotate_mask(mask: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A validity mask rotated like :func:`rotate_pano` (bilinear), conservatively: a bool H x W array.

    An output pixel is valid only when every source pixel its bilinear sample draws on with a non-zero
    weight is valid (the bilinear resample of the 0/1 mask is 1 there, up to rounding), so a value
    resampled with :func:`rotate_pano` ``order=1`` never mixes in a pixel the method marked invalid.
    Near the poles the clamped rows count as the source pixels they repeat.

    Raises:
        PanoScanError: as :func:`rotate_pano`, or ``mask`` is not bool / 0-1 integers.
    """
    m = np.asarray(mask)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.integer) or not np.isin(m, (0, 1)).all():
            raise PanoScanError(f"rotate_mask needs a bool (or 0/1 integer) mask, got dtype {m.dtype}")
    return rotate_pano(m.astype(np.float64), R, order=1) >= 1.0 - 1e-9
