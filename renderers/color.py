"""Colour maths: linear luminance from RGB and the sRGB transfer functions (pure functions).

Everything goes through colour-science (imported lazily): the luminance weights are the Y row of the
sRGB (Rec.709 primaries, D65) RGB -> XYZ matrix, and the transfer functions are ``colour.cctf_decoding`` /
``colour.cctf_encoding`` with ``"sRGB"``. Integer images are decoded through an exact lookup table built
with the same function, so an 8-bit or 16-bit image costs one gather.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

import numpy as np

__all__ = ["luminance_weights", "rgb_to_luminance", "srgb_decode", "srgb_encode", "decode_srgb_integer"]


def _colour() -> Any:
    with warnings.catch_warnings():
        # colour-science warns at import that matplotlib-based plotting is unavailable; we plot nothing.
        warnings.simplefilter("ignore")
        import colour
    return colour


@functools.lru_cache(maxsize=1)
def luminance_weights() -> tuple[float, float, float]:
    """The (R, G, B) weights of relative luminance Y for linear sRGB / Rec.709 primaries (D65)."""
    colour = _colour()
    row = np.asarray(colour.RGB_COLOURSPACES["sRGB"].matrix_RGB_to_XYZ, dtype=np.float64)[1]
    return float(row[0]), float(row[1]), float(row[2])


def rgb_to_luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative linear luminance Y of linear RGB (last axis of length 3), float32.

    Args:
        rgb: ``[..., 3]`` linear sRGB / Rec.709 values (any float or integer dtype).

    Returns:
        ``[...]`` float32 luminance.
    """
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"rgb_to_luminance: expected a last axis of length 3, got shape {rgb.shape}")
    w = np.asarray(luminance_weights(), dtype=np.float32)
    return (rgb.astype(np.float32, copy=False) @ w).astype(np.float32, copy=False)


def srgb_decode(x: np.ndarray) -> np.ndarray:
    """The sRGB EOTF^-1 (display-encoded [0, 1] -> linear), via ``colour.cctf_decoding(x, "sRGB")``."""
    colour = _colour()
    return np.asarray(colour.cctf_decoding(np.asarray(x, dtype=np.float64), "sRGB"), dtype=np.float32)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """The sRGB OETF (linear [0, 1] -> display-encoded), via ``colour.cctf_encoding(x, "sRGB")``."""
    colour = _colour()
    return np.asarray(colour.cctf_encoding(np.asarray(x, dtype=np.float64), "sRGB"), dtype=np.float32)


@functools.lru_cache(maxsize=4)
def _decode_lut(bits: int) -> np.ndarray:
    levels = (1 << bits) - 1
    lut = srgb_decode(np.arange(levels + 1, dtype=np.float64) / levels)
    lut.setflags(write=False)
    return lut


def decode_srgb_integer(img: np.ndarray) -> np.ndarray:
    """Linear float32 values of an 8-bit or 16-bit sRGB-encoded integer image (exact lookup table).

    Raises:
        ValueError: the dtype is not uint8 or uint16.
    """
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return _decode_lut(8)[img]
    if img.dtype == np.uint16:
        return _decode_lut(16)[img]
    raise ValueError(f"decode_srgb_integer: expected uint8 or uint16, got {img.dtype}")
