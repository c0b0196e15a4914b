"""Seeded, tileable procedural textures (pure numpy) and the photographs scikit-image ships offline.

Every function takes a ``numpy.random.Generator`` and a size and returns float32 arrays: ``[S, S]`` in
[0, 1] for masks and noise, ``[S, S, 3]`` LINEAR albedo for colour textures (colours are chosen as sRGB
display values and decoded, so "mid grey" is about 0.2 linear). All textures tile (periodic noise lattices,
mirrored photographs), because the meshes use ``repeat`` wrapping with UVs in physical units.

Photographs come from ``skimage.data`` files that are part of the scikit-image wheel (no download):
:data:`OFFLINE_IMAGES`. A photograph that fails to load falls back to fBm noise, so nothing ever downloads.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np

__all__ = ["OFFLINE_IMAGES", "PICTURES", "value_noise", "fbm", "skimage_gray", "skimage_rgb", "tint",
           "srgb_to_linear", "asphalt_road", "paving", "bricks", "grass", "gravel", "plaster", "wood_planks",
           "leaves", "bark", "facade", "fabric", "water", "resize"]

#: Grey-level ``skimage.data`` photographs used as material detail (all ship inside the wheel).
OFFLINE_IMAGES: tuple[str, ...] = ("brick", "grass", "gravel", "camera", "moon", "text")
#: Colour ``skimage.data`` photographs hung as pictures indoors.
PICTURES: tuple[str, ...] = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "retina",
                             "immunohistochemistry", "colorwheel")


def srgb_to_linear(c: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """Linear values of sRGB display values in [0, 1] (the piecewise sRGB EOTF), float32."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def resize(img: np.ndarray, size: int) -> np.ndarray:
    """Area/linear resize of a square image to ``size x size`` (cv2, imported lazily)."""
    import cv2

    if img.shape[0] == size and img.shape[1] == size:
        return img.astype(np.float32, copy=False)
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(img.astype(np.float32), (size, size), interpolation=interp)


def _smooth_periodic(grid: np.ndarray, size: int) -> np.ndarray:
    """Upsample a periodic lattice to ``size`` with smoothstep (C1) interpolation, wrapping at the edges."""
    gy, gx = grid.shape
    out = grid
    for axis, n in ((0, gy), (1, gx)):
        x = (np.arange(size) + 0.5) * n / size - 0.5
        i0 = np.floor(x).astype(np.int64)
        f = x - i0
        f = f * f * (3.0 - 2.0 * f)
        a = np.take(out, i0 % n, axis=axis)
        b = np.take(out, (i0 + 1) % n, axis=axis)
        shape = [1, 1]
        shape[axis] = size
        f = f.reshape(shape)
        out = a * (1.0 - f) + b * f
    return out


def value_noise(rng: np.random.Generator, size: int, cells: int | tuple[int, int]) -> np.ndarray:
    """Tileable value noise in [0, 1] on a ``cells`` lattice (int or (rows, cols)), ``[size, size]``."""
    cy, cx = (cells, cells) if isinstance(cells, int) else cells
    return _smooth_periodic(rng.random((max(1, cy), max(1, cx))), size).astype(np.float32)


def fbm(rng: np.random.Generator, size: int, cells: int = 4, octaves: int = 5, gain: float = 0.5,
        aspect: float = 1.0) -> np.ndarray:
    """Fractal (fBm) sum of value-noise octaves, normalised to [0, 1]; ``aspect`` stretches along x."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    cells = max(1, min(cells, size // 2))
    for k in range(octaves):
        c = cells * 2 ** k
        if c > max(size // 2, 1):
            break
        out += amp * value_noise(rng, size, (c, max(1, int(round(c / aspect)))))
        total += amp
        amp *= gain
    out /= max(total, 1e-9)
    lo, hi = float(out.min()), float(out.max())
    return ((out - lo) / max(hi - lo, 1e-6)).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _skimage_raw(name: str) -> np.ndarray | None:
    try:
        import skimage.data

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img = getattr(skimage.data, name)()
    except Exception:  # an absent file must never trigger a download or an error; noise replaces it
        return None
    img = np.asarray(img)
    if img.dtype == np.bool_:
        img = img.astype(np.float32)
    elif img.dtype.kind in "ui":
        img = img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    img = img.astype(np.float32)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    img.setflags(write=False)
    return img


def _square(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    s = min(h, w)
    return img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]


def skimage_gray(name: str, size: int, rng: np.random.Generator | None = None, tile: bool = True) -> np.ndarray:
    """A grey ``skimage.data`` photograph, mirrored to tile, ``[size, size]`` in [0, 1] (noise if missing)."""
    img = _skimage_raw(name)
    if img is None:
        return fbm(rng if rng is not None else np.random.default_rng(0), size, 8, 6)
    if img.ndim == 3:
        img = img @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    img = _square(img)
    if tile:
        img = np.concatenate([img, img[:, ::-1]], axis=1)
        img = np.concatenate([img, img[::-1]], axis=0)
    return np.clip(resize(img, size), 0.0, 1.0)


def skimage_rgb(name: str, size: tuple[int, int]) -> np.ndarray | None:
    """A colour ``skimage.data`` photograph resized to (h, w), as LINEAR RGB; None when it cannot load."""
    import cv2

    img = _skimage_raw(name)
    if img is None:
        return None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return srgb_to_linear(img)


def tint(gray: np.ndarray, color: tuple[float, float, float], contrast: float = 1.0) -> np.ndarray:
    """Colourise a [0, 1] grey pattern around an sRGB colour; returns linear RGB ``[S, S, 3]``."""
    g = (gray - gray.mean()) * contrast + 1.0
    c = np.asarray(color, np.float32)[None, None, :] * g[..., None]
    return srgb_to_linear(c)


def _vary(rng: np.random.Generator, color: np.ndarray | tuple[float, ...], amount: float) -> np.ndarray:
    c = np.asarray(color, np.float32)
    return np.clip(c * (1.0 + amount * (rng.random() - 0.5) * 2) + amount * 0.3 * (rng.random(3) - 0.5),
                   0.0, 1.0)


def asphalt_road(rng: np.random.Generator, size: int, *, lanes: int, edge_lines: bool, dash_frac: float,
                 color: tuple[float, float, float], marking: tuple[float, float, float],
                 wear: float) -> np.ndarray:
    """One tile of road: full road width across u, one dash period along v; linear RGB ``[S, S, 3]``."""
    g = 0.55 * skimage_gray("gravel", size, rng) + 0.45 * fbm(rng, size, 4, 6)
    patches = fbm(rng, size, 2, 3)
    rgb = tint(g, color, 0.55) * (0.8 + 0.4 * patches[..., None])
    u = (np.arange(size) + 0.5) / size
    v = (np.arange(size) + 0.5) / size
    mark = np.zeros((size, size), bool)
    line_w = 0.12 / max(lanes * 3.2, 1.0)
    if edge_lines:
        mark |= (np.abs(u - 0.04) < line_w)[None, :] | (np.abs(u - 0.96) < line_w)[None, :]
    for k in range(1, lanes):
        uc = k / lanes
        mark |= (np.abs(u - uc) < line_w)[None, :] & (v < dash_frac)[:, None]
    worn = fbm(rng, size, 16, 3) > wear
    m = (mark & worn).astype(np.float32)[..., None]
    return (rgb * (1 - m) + srgb_to_linear(marking) * m * (0.85 + 0.15 * g[..., None])).astype(np.float32)


def paving(rng: np.random.Generator, size: int, *, rows: int, cols: int, color: tuple[float, float, float],
           grout: tuple[float, float, float], variation: float, offset: float = 0.0,
           joint: float = 0.006) -> np.ndarray:
    """Paving slabs / floor tiles / bricks (``rows x cols`` per tile, alternate rows shifted by ``offset``).

    ``joint`` is the grout width as a fraction of the tile side; linear RGB.
    """
    y = (np.arange(size) + 0.5) / size * rows
    x = (np.arange(size) + 0.5) / size * cols
    r = np.floor(y).astype(int)
    xx = x[None, :] + offset * (r[:, None] % 2)
    c = np.floor(xx).astype(int) % cols
    fy, fx = y[:, None] - r[:, None], xx - np.floor(xx)
    jpx = max(joint, 1.0 / size)
    is_grout = (fy < jpx * rows) | (fx < jpx * cols)
    cell_col = np.stack([_vary(rng, color, variation) for _ in range(rows * cols)]).reshape(rows, cols, 3)
    base = cell_col[r[:, None] % rows, c]
    detail = 0.6 * fbm(rng, size, 8, 5) + 0.4 * skimage_gray("gravel", size, rng)
    rgb = srgb_to_linear(base * (0.8 + 0.4 * detail[..., None]))
    g_rgb = srgb_to_linear(grout) * (0.7 + 0.5 * detail[..., None])
    # joints thinner than a texel are blended by their coverage (no thick dark grid in small textures)
    alpha = min(1.0, joint * size / 1.5)
    return np.where(is_grout[..., None], alpha * g_rgb + (1 - alpha) * rgb, rgb).astype(np.float32)


def bricks(rng: np.random.Generator, size: int, *, rows: int, cols: int, color: tuple[float, float, float],
           mortar: tuple[float, float, float], variation: float, photo: bool) -> np.ndarray:
    """Brick bond (half offset) with per-brick colour, mortar, and (optionally) the skimage brick photo."""
    if photo:
        g = skimage_gray("brick", size, rng)
        return tint(g, color, 1.3)
    return paving(rng, size, rows=rows, cols=cols, color=color, grout=mortar, variation=variation, offset=0.5)


def grass(rng: np.random.Generator, size: int, color: tuple[float, float, float]) -> np.ndarray:
    """Lawn: the skimage grass photo plus large-scale colour patches, linear RGB."""
    g = skimage_gray("grass", size, rng)
    patches = fbm(rng, size, 3, 4)
    base = tint(g, color, 1.2)
    dry = srgb_to_linear((0.55, 0.5, 0.3))[None, None, :] * (0.6 + 0.8 * g[..., None])
    w = np.clip((patches - 0.6) * 2.5, 0, 1)[..., None]
    return (base * (1 - w) + dry * w).astype(np.float32)


def gravel(rng: np.random.Generator, size: int, color: tuple[float, float, float]) -> np.ndarray:
    """Gravel path: the skimage gravel photo tinted."""
    return tint(skimage_gray("gravel", size, rng), color, 1.1)


def plaster(rng: np.random.Generator, size: int, color: tuple[float, float, float], rough: float = 0.25,
            stains: float = 0.2) -> np.ndarray:
    """Painted render / concrete: fBm roughness, large-scale stains."""
    fine = fbm(rng, size, 32, 4)
    big = fbm(rng, size, 2, 4)
    g = 1.0 + rough * (fine - 0.5) - stains * np.clip(big - 0.5, 0, 1)
    return srgb_to_linear(np.asarray(color, np.float32)[None, None, :] * g[..., None])


def wood_planks(rng: np.random.Generator, size: int, color: tuple[float, float, float], planks: int) -> np.ndarray:
    """Floorboards along v: stretched noise grain, per-plank tone, dark joints."""
    grain = fbm(rng, size, 6, 5, aspect=12.0)
    x = (np.arange(size) + 0.5) / size * planks
    p = np.floor(x).astype(int)
    tones = np.stack([_vary(rng, color, 0.25) for _ in range(planks)])
    base = tones[p][None, :, :] * (0.75 + 0.5 * grain[..., None])
    joint = ((x - p) < 0.03)[None, :, None]
    ends = np.zeros((size, size, 1), bool)
    for k in range(planks):
        v0 = rng.random()
        rows = int(v0 * size)
        cols = slice(int(k * size / planks), int((k + 1) * size / planks))
        ends[max(rows - 1, 0):rows + 1, cols] = True
    return srgb_to_linear(np.where(joint | ends, base * 0.45, base))


def leaves(rng: np.random.Generator, size: int, color: tuple[float, float, float]) -> np.ndarray:
    """Foliage: high-frequency clumps with dark gaps and light-green highlights."""
    n = 0.6 * fbm(rng, size, 24, 3) + 0.4 * fbm(rng, size, 64, 2)
    spots = (fbm(rng, size, 48, 2) > 0.65).astype(np.float32)
    g = 0.5 + 0.9 * (n - 0.5) + 0.25 * spots
    return srgb_to_linear(np.asarray(color, np.float32)[None, None, :] * np.clip(g, 0.2, 1.6)[..., None])


def bark(rng: np.random.Generator, size: int, color: tuple[float, float, float]) -> np.ndarray:
    """Tree bark: vertically stretched noise (v is the trunk axis)."""
    g = fbm(rng, size, 8, 5, aspect=1 / 6.0)
    return tint(g, color, 1.4)


def fabric(rng: np.random.Generator, size: int, color: tuple[float, float, float], stripes: int = 0) -> np.ndarray:
    """Upholstery / carpet: fine weave noise, optional stripes."""
    g = 0.7 + 0.3 * fbm(rng, size, 64, 2)
    c = np.broadcast_to(np.asarray(color, np.float32), (size, size, 3)).copy()
    if stripes:
        x = (np.arange(size) + 0.5) / size * stripes
        alt = _vary(rng, color, 0.5)
        c[:, (np.floor(x).astype(int) % 2) == 1] = alt
    return srgb_to_linear(c * g[..., None])


def water(rng: np.random.Generator, size: int) -> np.ndarray:
    """Fountain water tint (used under a smooth specular coat)."""
    return tint(fbm(rng, size, 8, 4), (0.18, 0.3, 0.33), 0.6)


def facade(rng: np.random.Generator, wall: np.ndarray, *, px_per_m: float, bay_w: float, floor_h: float,
           bays: int, floors: int, win_w: float, win_h: float, sill: float, frame: tuple[float, float, float],
           glass: tuple[float, float, float], blinds: float, lit: float, floor_band: bool,
           band_color: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A facade block of ``bays x floors`` windows over a wall texture.

    Returns:
        (rgb linear ``[h, w, 3]``, glass mask ``[h, w]`` in [0, 1]): the mask marks the panes (rendered as a
        reflective coat over the dark glass colour).
    """
    w_px = max(8, int(round(bays * bay_w * px_per_m)))
    h_px = max(8, int(round(floors * floor_h * px_per_m)))
    base = np.tile(wall, (int(np.ceil(h_px / wall.shape[0])), int(np.ceil(w_px / wall.shape[1])), 1))[:h_px, :w_px]
    rgb = base.copy()
    mask = np.zeros((h_px, w_px), np.float32)
    fr = srgb_to_linear(frame)
    gl = srgb_to_linear(glass)
    t = max(1, int(round(0.06 * px_per_m)))
    for f in range(floors):
        y0 = int(round((f * floor_h + sill) * px_per_m))
        y1 = int(round((f * floor_h + sill + win_h) * px_per_m))
        if floor_band:
            yb = int(round(f * floor_h * px_per_m))
            rgb[yb:yb + max(1, int(0.18 * px_per_m))] = srgb_to_linear(band_color)
        for b in range(bays):
            x0 = int(round((b * bay_w + (bay_w - win_w) / 2) * px_per_m))
            x1 = int(round((b * bay_w + (bay_w + win_w) / 2) * px_per_m))
            rgb[y0 - t:y1 + t, x0 - t:x1 + t] = fr
            pane = gl * (0.7 + 0.6 * rng.random())
            rgb[y0:y1, x0:x1] = pane
            mask[y0:y1, x0:x1] = 1.0
            r = rng.random()
            if r < blinds:  # a blind or curtain drawn part-way: diffuse, lighter, no reflection
                yd = y0 + int((y1 - y0) * rng.uniform(0.2, 1.0))
                cur = srgb_to_linear(_vary(rng, (0.75, 0.7, 0.6), 0.3))
                rgb[y0:yd, x0:x1] = cur
                mask[y0:yd, x0:x1] = 0.3
            elif r < blinds + lit:  # a warm interior behind the glass
                rgb[y0:y1, x0:x1] = srgb_to_linear(_vary(rng, (0.55, 0.45, 0.3), 0.3))
                mask[y0:y1, x0:x1] = 0.6
            # mullion
            xm = (x0 + x1) // 2
            rgb[y0:y1, xm - t // 2 - 1:xm + t // 2 + 1] = fr
            mask[y0:y1, xm - t // 2 - 1:xm + t // 2 + 1] = 0.0
            # sill
            rgb[y1 + t:y1 + 2 * t + 1, x0 - 2 * t:x1 + 2 * t] = fr * 0.8
    return rgb.astype(np.float32), mask
