"""Rendering views into the docs/FORMAT.md equirectangular map (pure numpy).

Each view is a float image, a camera (a :class:`panoscan.geometry.Camera`: its lens model is applied, so
distorted sensor frames and undistorted pinhole views both work) and its camera-to-world rotation. Every
panorama pixel centre's direction is taken into each camera, projected, sampled bilinearly and blended with
a feather weight (a tent falling to zero at the image border), so seams between views fade instead of
stepping. The mask is the set of pixels some view covers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["render_equirect", "feather"]


def feather(height: int, width: int) -> np.ndarray:
    """The ``[height, width]`` blend weight of a view: the product of 1-D tents, > 0 inside, ~0 at the rim."""
    def tent(n: int) -> np.ndarray:
        c = (np.arange(n) + 0.5) / n
        return np.minimum(c, 1.0 - c) * 2.0
    return np.outer(tent(height), tent(width)).astype(np.float64)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros(x.shape, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros(y.shape, np.int64)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def render_equirect(images: Sequence[np.ndarray], cameras: Sequence[Any], rotations: np.ndarray,
                    pano_shape: tuple[int, int], *, valid: Sequence[np.ndarray | None] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Blend views into an ``H x W`` equirectangular map.

    Args:
        images: one float ``[h, w]`` image per view.
        cameras: one camera per view (``project`` and ``width``/``height``, e.g. panoscan.geometry.Camera).
        rotations: ``[N, 3, 3]`` camera-to-world rotations, one per view.
        pano_shape: (H, W) of the output.
        valid: optional per-view bool ``[h, w]`` maps of pixels holding data (None = all).

    Returns:
        (luma float32 [H, W], mask bool [H, W]): the feather-weighted mean of the views, 0 where none sees.

    Raises:
        PanoScanError: the numbers of images, cameras and rotations differ, or an image does not match its
            camera.
    """
    from panoscan.geometry import equirect_grid_dirs

    R = np.asarray(rotations, dtype=np.float64)
    if not (len(images) == len(cameras) == len(R)) or (valid is not None and len(valid) != len(images)):
        raise PanoScanError(f"render_equirect: {len(images)} images, {len(cameras)} cameras and {len(R)} "
                            "rotations (and valid maps) must match")
    H, W = int(pano_shape[0]), int(pano_shape[1])
    dirs = equirect_grid_dirs(H, W).reshape(-1, 3)
    acc = np.zeros(H * W)
    wsum = np.zeros(H * W)
    for k, (img, cam) in enumerate(zip(images, cameras)):
        img = np.asarray(img, dtype=np.float64)
        if img.shape != (cam.height, cam.width):
            raise PanoScanError(f"render_equirect: view {k} is {img.shape}, its camera {cam.height} x {cam.width}")
        wmap = feather(cam.height, cam.width)
        if valid is not None and valid[k] is not None:
            wmap = wmap * np.asarray(valid[k], dtype=bool)
        d_cam = dirs @ R[k]  # rows: R^T d
        ahead = d_cam[:, 2] > 1e-6
        idx = np.flatnonzero(ahead)
        px, ok = cam.project(d_cam[idx])
        idx, px = idx[ok], px[ok]
        if not len(idx):
            continue
        wk = _bilinear(wmap, px[:, 0], px[:, 1])
        acc[idx] += wk * _bilinear(img, px[:, 0], px[:, 1])
        wsum[idx] += wk
    mask = wsum > 1e-9
    luma = np.zeros(H * W)
    luma[mask] = acc[mask] / wsum[mask]
    return luma.reshape(H, W).astype(np.float32), mask.reshape(H, W)
