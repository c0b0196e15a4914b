"""Input checks and colour conversions shared by the image metrics (pure numpy, no heavy imports)."""

from __future__ import annotations

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["as_image", "as_pair", "as_mask", "to_gray", "RANGE_TOL"]

#: How far outside [0, 1] a value may stray (float32 rounding) before it is an error; such values are clipped.
RANGE_TOL = 1e-6

#: cv2.COLOR_RGB2GRAY / ITU-R BT.601 luma weights (the SSIM protocol of the reference table).
_BT601 = (0.299, 0.587, 0.114)


def as_image(x: object, name: str = "image", *, min_side: int = 1) -> np.ndarray:
    """Check an image and return it as a new float64 array in [0, 1].

    Args:
        x: H x W (luma) or H x W x 3 (RGB) real values in [0, 1].
        name: names the argument in error messages.
        min_side: the smallest allowed height and width.

    Raises:
        PanoScanError: wrong shape, non-real dtype, NaN/inf, or values outside [0, 1].
    """
    a = np.asarray(x)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise PanoScanError(f"{name}: dtype {a.dtype} is not a real number type; expected float values in [0, 1]")
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise PanoScanError(f"{name}: shape {a.shape} is not H x W (luma) or H x W x 3 (RGB)")
    if min(a.shape[:2]) < min_side:
        raise PanoScanError(f"{name}: shape {a.shape} is too small; this metric needs at least "
                            f"{min_side} x {min_side} pixels")
    a = a.astype(np.float64)  # always a copy: callers' arrays are never touched
    if not np.isfinite(a).all():
        raise PanoScanError(f"{name}: {int((~np.isfinite(a)).sum())} non-finite values (NaN or inf); "
                            "expected values in [0, 1]")
    lo, hi = float(a.min()), float(a.max())
    if lo < -RANGE_TOL or hi > 1 + RANGE_TOL:
        raise PanoScanError(f"{name}: values span [{lo:.6g}, {hi:.6g}], outside [0, 1] (scale 8-bit images "
                            "by 1/255)")
    np.clip(a, 0.0, 1.0, out=a)
    return a


def as_pair(pred: object, gt: object, *, min_side: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Check a prediction and its reference: both valid images of the same shape."""
    p = as_image(pred, "pred", min_side=min_side)
    g = as_image(gt, "gt", min_side=min_side)
    if p.shape != g.shape:
        raise PanoScanError(f"pred has shape {p.shape} but gt has shape {g.shape}; they must match")
    return p, g


def as_mask(mask: object | None, shape: tuple[int, ...], *, allow_empty: bool = False) -> np.ndarray | None:
    """Check a validity mask and return it as a new bool array (``None`` stays ``None``: every pixel).

    Args:
        mask: H x W of bool or 0/1 numbers (True / 1 = the pixel is scored).
        shape: the image's shape; the mask must match its first two dims.
        allow_empty: accept a mask that selects nothing.

    Raises:
        PanoScanError: wrong shape, values other than 0/1, or an empty mask.
    """
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape[:2]):
        raise PanoScanError(f"mask has shape {m.shape}, expected {tuple(shape[:2])} (the image's H x W)")
    if m.dtype != bool:
        if not (np.issubdtype(m.dtype, np.number)):
            raise PanoScanError(f"mask: dtype {m.dtype} is not bool or numeric 0/1")
        bad = ~((m == 0) | (m == 1))
        if bad.any():
            raise PanoScanError(f"mask: {int(bad.sum())} values other than 0 and 1 (e.g. {m[bad].flat[0]!r})")
        m = m != 0
    else:
        m = m.copy()
    if not allow_empty and not m.any():
        raise PanoScanError("mask selects no pixels: nothing to score")
    return m


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """Luma of an H x W x 3 RGB image with the ITU-R BT.601 weights of OpenCV's RGB2GRAY (float, unrounded).

    An H x W array is returned unchanged (as a copy).
    """
    if rgb.ndim == 2:
        return rgb.copy()
    return rgb[..., 0] * _BT601[0] + rgb[..., 1] * _BT601[1] + rgb[..., 2] * _BT601[2]
