"""Contact sheets: a labelled grid of images (used by ``panoscan inspect``), cv2 imported lazily."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["to_uint8", "fit_text", "make_grid", "write_png"]

#: The smallest font scale a label is drawn at (OpenCV Hershey simplex; about 7 px tall): smaller is unreadable.
MIN_FONT_SCALE = 0.3


def to_uint8(img: np.ndarray) -> np.ndarray:
    """A display image as uint8 RGB ``[h, w, 3]``: uint8 passes through, floats are read as [0, 1]."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise PanoScanError(f"contact sheet: expected an H x W or H x W x 3 image, got shape {a.shape}")
    a = a[..., :3]
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    a = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.ascontiguousarray(np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8))


def fit_text(text: str, width: int, scale: float, *, min_scale: float = MIN_FONT_SCALE, thickness: int = 1,
             pad: int = 4) -> tuple[str, float]:
    """``(text, font scale)`` that fit a ``width``-pixel tile with ``pad`` pixels either side.

    The font shrinks from ``scale`` (at most to ``min_scale``) until the text fits; a text too long even then
    is cut, ending in ``...``. A label therefore never runs past its tile (into the next one, or clipped
    mid-letter), however small the tiles (``panoscan inspect --height 64``).

    Raises:
        PanoScanError: ``width`` < 1, ``pad`` < 0, or a scale that is not positive (``min_scale <= scale``).
    """
    import cv2

    if int(width) < 1:
        raise PanoScanError(f"fit_text: width must be >= 1 pixel, got {width}")
    if int(pad) < 0:
        raise PanoScanError(f"fit_text: pad must be >= 0, got {pad}")
    if not (0 < min_scale <= scale):
        raise PanoScanError(f"fit_text: need 0 < min_scale <= scale, got min_scale={min_scale}, scale={scale}")
    room = max(1, int(width) - 2 * int(pad))
    font = cv2.FONT_HERSHEY_SIMPLEX

    def size(t: str, s: float) -> int:
        return cv2.getTextSize(t, font, s, thickness)[0][0]

    wide = size(text, scale)
    if wide <= room:
        return text, scale
    s = max(min_scale, scale * room / wide)
    while s > min_scale and size(text, s) > room:  # getTextSize rounds: step down until it fits
        s = max(min_scale, s - 0.01)
    if size(text, s) <= room:
        return text, s
    cut = text
    while cut and size(cut + "...", s) > room:
        cut = cut[:-1]
    return (cut.rstrip() + "..." if cut else ""), s


def make_grid(images: Sequence[np.ndarray], labels: Sequence[str] | None = None, cols: int = 4, *,
              tile_width: int | None = None, gap: int = 4, background: int = 24) -> np.ndarray:
    """Lay images out in a grid with a caption on each; returns uint8 RGB.

    Args:
        images: display-referred images (uint8, or float in [0, 1]; grey or RGB). Each is resized to
            ``tile_width`` keeping its aspect (default: the first image's width).
        labels: one caption per image (drawn top-left on a dark band), or None.
        cols: tiles per row.
        tile_width: width of every tile in pixels.
        gap: pixels between tiles.
        background: grey level of the gaps.
    """
    import cv2

    if not len(images):
        raise PanoScanError("contact sheet: no images")
    if labels is not None and len(labels) != len(images):
        raise PanoScanError(f"contact sheet: {len(labels)} labels for {len(images)} images")
    if cols < 1:
        raise PanoScanError(f"contact sheet: cols must be >= 1, got {cols}")
    tiles = [to_uint8(im) for im in images]
    tw = int(tile_width or tiles[0].shape[1])
    resized = []
    for t in tiles:
        th = max(1, int(round(t.shape[0] * tw / t.shape[1])))
        interp = cv2.INTER_AREA if t.shape[1] > tw else cv2.INTER_LINEAR
        resized.append(cv2.resize(t, (tw, th), interpolation=interp) if t.shape[1] != tw else t.copy())
    th = max(t.shape[0] for t in resized)
    cols = min(cols, len(resized))
    rows = (len(resized) + cols - 1) // cols
    sheet = np.full((rows * th + (rows + 1) * gap, cols * tw + (cols + 1) * gap, 3), background, np.uint8)
    scale = max(0.35, min(1.0, tw / 700.0))  # the font grows with the tiles; fit_text shrinks it to fit
    for k, t in enumerate(resized):
        r, c = divmod(k, cols)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        if labels is not None and labels[k]:
            text, s = fit_text(labels[k], tw, scale)
            (w_txt, h_txt), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, s, 1)
            band = min(t.shape[0], h_txt + base + 6)
            t[:band, :min(tw, w_txt + 8)] = (t[:band, :min(tw, w_txt + 8)] * 0.35).astype(np.uint8)
            cv2.putText(t, text, (4, h_txt + 3), cv2.FONT_HERSHEY_SIMPLEX, s, (255, 255, 255), 1, cv2.LINE_AA)
        sheet[y:y + t.shape[0], x:x + tw] = t
    return sheet


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write a uint8 RGB image as PNG (parent folders created); returns the path."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(to_uint8(rgb)[..., ::-1])):
        raise PanoScanError(f"cannot write PNG {path}")
    return path
