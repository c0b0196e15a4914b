"""Ground truth of a scene: the display-referred luma panorama and the coverage mask (docs/FORMAT.md).

``gt_luma = sRGB_OETF(clip(area(Y) / y_white, 0, 1))``: the linear luminance is reduced to the ground-truth
size with an area (box) filter in linear light, divided by the white level, clipped and sRGB-encoded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["area_resize", "gt_linear", "gt_luma", "gt_coverage"]


def area_resize(img: np.ndarray, H: int, W: int) -> np.ndarray:
    """Antialiased area resize of an H0 x W0 (x C) image to H x W, float32.

    A reduction by integer factors is the exact block mean; other reductions weight each source pixel by
    its overlap with the target pixel (``cv2.INTER_AREA``); enlargements are bilinear. The input is not
    modified.

    Raises:
        PanoScanError: the target size is not positive or the image is not 2-D / 3-D.
    """
    img = np.asarray(img)
    H, W = int(H), int(W)
    if H < 1 or W < 1:
        raise PanoScanError(f"area_resize: target size must be positive, got {H}x{W}")
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise PanoScanError(f"area_resize: expected an HxW or HxWxC image, got shape {img.shape}")
    src = img.astype(np.float32, copy=False)
    h0, w0 = src.shape[:2]
    if (h0, w0) == (H, W):
        return src.copy() if src is img else src
    if h0 % H == 0 and w0 % W == 0:
        fy, fx = h0 // H, w0 // W
        blocks = src.reshape(H, fy, W, fx, *src.shape[2:])
        return blocks.mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
    import cv2

    channels = src.shape[2] if src.ndim == 3 else 1
    if channels > 4:  # cv2.resize handles at most 4 channels at a time reliably
        return np.stack([area_resize(src[..., c], H, W) for c in range(channels)], axis=-1)
    interp = cv2.INTER_AREA if (H <= h0 and W <= w0) else cv2.INTER_LINEAR
    out = cv2.resize(np.ascontiguousarray(src), (W, H), interpolation=interp)
    if src.ndim == 3 and out.ndim == 2:
        out = out[..., None]
    return out.astype(np.float32, copy=False)


def _as_linear(panorama: Any) -> tuple[np.ndarray, float | None]:
    lum = getattr(panorama, "luminance", None)
    if lum is not None:
        return np.asarray(lum), float(getattr(panorama, "y_white", 1.0))
    return np.asarray(panorama), None


def gt_linear(panorama_linear: Any, H: int = 512, W: int = 1024) -> np.ndarray:
    """The linear luminance reduced to H x W with :func:`area_resize` (float32).

    Args:
        panorama_linear: H0 x W0 linear luminance, or a :class:`~renderers.panorama.Panorama`.
        H: ground-truth height.
        W: ground-truth width (2 H).
    """
    lum, _ = _as_linear(panorama_linear)
    if lum.ndim != 2:
        raise PanoScanError(f"gt_linear: expected an HxW luminance panorama, got shape {lum.shape}")
    return area_resize(lum, H, W)


def gt_luma(panorama_linear: Any, H: int = 512, W: int = 1024, y_white: float | None = None) -> np.ndarray:
    """The ground-truth luma panorama of docs/FORMAT.md: ``sRGB_OETF(clip(area(Y) / y_white, 0, 1))``.

    Args:
        panorama_linear: H0 x W0 linear luminance, or a :class:`~renderers.panorama.Panorama`.
        H: ground-truth height.
        W: ground-truth width (2 H).
        y_white: the luminance shown as white; None means the panorama's ``y_white`` for a Panorama and
            1.0 for an array.

    Returns:
        H x W float32 in [0, 1].

    Raises:
        PanoScanError: y_white is not positive and finite, or the panorama is not 2-D.
    """
    from renderers.color import srgb_encode

    lum, own_white = _as_linear(panorama_linear)
    white = y_white if y_white is not None else (own_white if own_white is not None else 1.0)
    if not (np.isfinite(white) and white > 0):
        raise PanoScanError(f"gt_luma: y_white must be positive and finite, got {white}")
    lin = gt_linear(lum, H, W)
    return srgb_encode(np.clip(lin / np.float32(white), 0.0, 1.0)).astype(np.float32)


def gt_coverage(camera: Any, rotations: np.ndarray, H: int = 512, W: int = 1024) -> np.ndarray:
    """uint8 H x W mask: 1 where some camera rotation (``[T, 3, 3]`` camera-to-world) sees the pixel centre.

    A thin wrapper of :func:`panoscan.geometry.coverage_mask`.
    """
    from panoscan.geometry import coverage_mask

    return coverage_mask(camera, np.asarray(rotations, dtype=np.float64), int(H), int(W))
