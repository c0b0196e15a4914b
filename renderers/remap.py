"""The ``remap`` renderer: views of an equirectangular panorama through a real (distorted) lens, fast.

For every sensor pixel the renderer keeps the unit bearing of its centre through the lens model
(``camera.bearings()``: exact rays through the distortion, so the frame is a real lens image). A frame is
then one numba kernel, parallel over rows: rotate the bearing by R (camera-to-world), map it to the
docs/FORMAT.md equirectangular coordinates (u, v), and sample the panorama bilinearly at (u - 0.5, v - 0.5) in
integer-centre pixel units. Sampling wraps across the phi = +-pi seam and reflects across the poles (the
row "above" row 0 is row 0 at longitude + 180 deg), so there is no seam anywhere on the sphere.

Precision: the rotation and the angles are float32 (eight pixels an AVX2 instruction), the pixel
coordinates formed from them in float64, the bilinear blend in float32 (the panorama's own precision).
Sample positions are within 2.5e-4 px of the exact ones on a 4096-column panorama (tests/renderers:
random rotations and directions over the whole sphere; 1.4e-4 px in dvxplorer views): at one pixel of
motion per frame, under 1 us of event time at a 3.5 ms frame spacing.

Antialiasing: when the panorama is denser than the sensor samples it, point samples would alias. The
renderer keeps a "rip-map" of each panorama: area-averaged (2 x 2 box) levels L of H / 2^L rows, each also
reduced further in longitude only (k = 0, 1, ...: W / 2^(L + k) columns, pairs of columns averaged). A
pixel samples it at the level whose latitude pitch pi / H_L matches the sensor's angular pixel pitch at that
pixel (the larger angle to its right / lower neighbour; linear between two levels), and at the extra
longitude level where the columns' true angular pitch, (2 pi / W_L) 2^k cos(latitude), matches too (linear
between two). So the view of a panorama near its poles, where columns crowd together, is filtered as well
as at the equator. The latitude level depends only on the camera and the panorama height (computed once);
the longitude level needs the pixel's latitude (per frame; a log2 only beyond ~45 deg latitude).

One level for the whole sensor: when the latitude levels of all the sensor's pixels lie within
``lod_spread`` octaves of each other (0.25 for the dvxplorer preset on a 2048-row panorama, 0.41 for a
60-degree pinhole), every pixel samples one pre-filtered level at their middle, ``(1 - f) L_l + f
up(L_{l+1})`` (``up``: level l + 1 sampled bilinearly at level l's texel centres), instead of blending two
per pixel: on rows without longitude reductions one bilinear sample instead of two, each pixel's latitude
filter within half the spread of its own pitch. Wider spreads (wide-angle lenses) and levels of odd
height keep the per-pixel blend.
"""

from __future__ import annotations

import math
import weakref
import zlib
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from panoscan.errors import PanoScanError
from renderers.base import Renderer

__all__ = ["RemapConfig", "RemapRenderer", "check_rotations", "check_panorama", "sensor_pitch"]


@dataclass(frozen=True)
class RemapConfig:
    """Configuration of the remap renderer.

    Attributes:
        antialias: sample an area-averaged rip-map at the sensor's pixel pitch; off gives plain bilinear
            point samples of the full-resolution panorama.
        lod_bias: added to the pyramid level (positive: blurrier, negative: sharper, more aliasing).
        lod_spread: when the sensor's latitude levels span at most this many octaves, all pixels sample one
            pre-filtered level at their middle (one bilinear sample per pixel, each pixel's filter off its
            own pitch by at most half the spread; see the module notes); 0 keeps the per-pixel blend of two
            levels except where all pixels share one level.
        max_levels: most pyramid levels kept (level 0 is the panorama itself).
        threads: numba threads for a render call; 0 uses numba's current setting.
    """

    antialias: bool = True
    lod_bias: float = 0.0
    lod_spread: float = 0.5
    max_levels: int = 10
    threads: int = 0


def check_panorama(panorama: Any, *, finite: bool = True) -> np.ndarray:
    """The H x W float32 luminance of a panorama array (or :class:`~renderers.panorama.Panorama`).

    ``finite=False`` leaves the scan for NaN / Inf to the caller (a renderer does it once per panorama,
    when it builds what it samples, not at every call: 3.3 ms a call on a 2048 x 4096 panorama).

    Raises:
        PanoScanError: not 2-D, not W = 2H, too small, or not finite.
    """
    lum = getattr(panorama, "luminance", panorama)
    arr = np.asarray(lum)
    if arr.ndim != 2 or arr.shape[1] != 2 * arr.shape[0] or arr.shape[0] < 2:
        raise PanoScanError(f"panorama must be an H x W luminance array with W = 2H, got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if finite:
        check_finite(arr)
    return arr


def check_finite(pano: np.ndarray) -> None:
    """Raise when the panorama holds NaN or Inf values."""
    if not np.isfinite(pano).all():
        raise PanoScanError("panorama holds NaN or Inf values (expected finite linear luminance)")


def check_out(out: Any, shape: tuple[int, int, int]) -> np.ndarray:
    """``out`` as the C-contiguous float32 array of ``shape`` a renderer fills, or a clear error."""
    if not (isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == shape
            and out.flags.c_contiguous and out.flags.writeable):
        got = f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise PanoScanError(f"out must be a writeable C-contiguous float32 array of shape {shape}, got {got}")
    return out


def check_rotations(rotations: Any) -> np.ndarray:
    """``[T, 3, 3]`` float64 rotation matrices (a single 3 x 3 becomes T = 1).

    Raises:
        PanoScanError: wrong shape, not finite, or not a rotation (orthonormal with det +1, to 1e-4).
    """
    R = np.asarray(rotations, dtype=np.float64)
    if R.shape == (3, 3):
        R = R[None]
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise PanoScanError(f"rotations must have shape [T, 3, 3], got {R.shape}")
    if not np.isfinite(R).all():
        raise PanoScanError("rotations hold NaN or Inf values")
    if len(R):
        err = np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)).max()
        det = np.linalg.det(R)
        if err > 1e-4 or np.any(det < 0):
            raise PanoScanError(f"rotations must be orthonormal with det +1 (max |R^T R - I| = {err:.2g}, "
                                f"min det = {det.min():.3g})")
    return np.ascontiguousarray(R)


def sensor_pitch(bearings: np.ndarray) -> np.ndarray:
    """Angular pixel pitch (radians) of every sensor pixel: the larger angle to its right / lower neighbour."""
    b = np.asarray(bearings, dtype=np.float64)
    h, w = b.shape[:2]

    def angle(a: np.ndarray, c: np.ndarray) -> np.ndarray:
        return 2.0 * np.arcsin(np.clip(np.linalg.norm(a - c, axis=-1) / 2.0, 0.0, 1.0))

    ax = angle(b[:, 1:], b[:, :-1]) if w > 1 else np.zeros((h, 0))
    ay = angle(b[1:], b[:-1]) if h > 1 else np.zeros((0, w))
    px = np.zeros((h, w))
    py = np.zeros((h, w))
    if w > 1:
        px[:, :-1] = ax
        px[:, -1] = ax[:, -1]
    if h > 1:
        py[:-1] = ay
        py[-1] = ay[-1]
    return np.maximum(px, py)


#: Most extra longitude-only reductions of a level (enough down to cos(latitude) = 1 / 256).
_MAX_LON_LEVELS = 8
#: Longitude reduction starts when the columns are denser than the sensor pitch by more than 2^this (sqrt 2,
#: i.e. beyond 45 deg latitude when the latitude level fits exactly), like trilinear filtering's slack.
_LON_SLACK = 0.5
#: Sensor rows per parallel task (scratch buffers are allocated once per task).
_ROWS_PER_TASK = 8


def build_pyramid(pano: np.ndarray, max_levels: int) -> list[np.ndarray]:
    """Area-downsampled pyramid: level L is H / 2^L x W / 2^L (2 x 2 block means), down to H = 2."""
    from renderers.gt import area_resize

    levels = [pano]
    for _ in range(n_pyramid_levels(pano.shape[0], max_levels) - 1):
        h = levels[-1].shape[0] // 2
        levels.append(area_resize(levels[-1], h, 2 * h))
    return levels


def n_pyramid_levels(height: int, max_levels: int) -> int:
    """How many levels :func:`build_pyramid` makes for a panorama of ``height`` rows."""
    n, h = 1, int(height)
    while n < max_levels and h >= 4:
        h //= 2
        n += 1
    return n


def _halves_exactly(height: int, star: float) -> bool:
    """Whether the pyramid level below ``star`` has exactly twice the rows of the next (an even height).

    :func:`upsample2` needs that; an odd level (a 1125-row panorama, or 375 rows three levels below a
    3000-row one) keeps the per-pixel blend, which samples each level in its own coordinates.
    """
    lv = int(math.floor(star))
    return star == lv or (int(height) >> lv) % 2 == 0


def upsample2(level: np.ndarray) -> np.ndarray:
    """An h x w level sampled bilinearly at the texel centres of the 2h x 2w level above it.

    A texel centre of the finer level lies a quarter texel from the nearest coarse one, so each output is
    ``0.75 * near + 0.25 * far`` in each direction, across the pole and the seam as :func:`pad_level` does.
    """
    P = pad_level(level)
    h, w = level.shape
    rows = np.empty((2 * h, w + 2), dtype=np.float32)
    rows[0::2] = 0.25 * P[0:h] + 0.75 * P[1:h + 1]
    rows[1::2] = 0.75 * P[1:h + 1] + 0.25 * P[2:h + 2]
    out = np.empty((2 * h, 2 * w), dtype=np.float32)
    out[:, 0::2] = 0.25 * rows[:, 0:w] + 0.75 * rows[:, 1:w + 1]
    out[:, 1::2] = 0.75 * rows[:, 1:w + 1] + 0.25 * rows[:, 2:w + 2]
    return out


def longitude_levels(level: np.ndarray, max_extra: int) -> list[np.ndarray]:
    """A level and its longitude-only reductions (pairs of columns averaged), widths kept even and >= 4."""
    out = [level]
    while len(out) <= max_extra and out[-1].shape[1] % 4 == 0 and out[-1].shape[1] >= 8:
        a = out[-1]
        out.append(0.5 * (a[:, 0::2] + a[:, 1::2]))
    return out


def pad_level(level: np.ndarray) -> np.ndarray:
    """An H x W level padded to (H + 2) x (W + 2) so that bilinear taps never need a branch.

    Rows -1 and H are rows 0 and H - 1 at longitude + 180 deg (the sphere continues across the pole);
    columns -1 and W wrap around the phi = +-pi seam. W must be even.
    """
    H, W = level.shape
    rows = np.concatenate([np.roll(level[:1], W // 2, axis=1), level, np.roll(level[-1:], W // 2, axis=1)])
    return np.ascontiguousarray(np.concatenate([rows[:, -1:], rows, rows[:, :1]], axis=1), dtype=np.float32)


@numba.njit(inline="always", fastmath=True, cache=True)
def _sample(pyr, off, H, W, a, b):  # pragma: no cover - compiled
    """Bilinear sample of a padded H x W level at longitude ``a`` and latitude ``b`` (radians, float32).

    Pixel centres are at phi = ((j + 0.5) / W - 0.5) 2 pi, theta = ((i + 0.5) / H - 0.5) pi. The pixel
    coordinates are formed in float64: float32 radians round by at most 8e-5 px at W = 4096, a float32
    unit-square coordinate by 2.4e-4 px.
    """
    u = np.float64(a) * (W * _INV_2PI64) + (0.5 * W - 0.5)
    v = np.float64(b) * (H * _INV_PI64) + (0.5 * H - 0.5)
    xf = math.floor(u)
    yf = math.floor(v)
    fx = np.float32(u - xf)
    fy = np.float32(v - yf)
    xi = min(max(int(xf) + 1, 0), W)
    yi = min(max(int(yf) + 1, 0), H)
    stride = W + 2
    base = off + yi * stride + xi
    one = np.float32(1.0)
    top = (one - fx) * pyr[base] + fx * pyr[base + 1]
    bot = (one - fx) * pyr[base + stride] + fx * pyr[base + stride + 1]
    return np.float64((one - fy) * top + fy * bot)  # the blends of levels downstream in float64, as before


@numba.njit(inline="always", fastmath=True, cache=True)
def _sample_level(pyr, offs, hs, ws, kmax, nk, L, kx, a, b):  # pragma: no cover - compiled
    """Sample latitude level L at continuous extra longitude level kx >= 0 (linear between two)."""
    k0 = int(kx)
    fk = kx - k0
    if k0 >= kmax[L]:
        k0 = kmax[L]
        fk = 0.0
    i = L * nk + k0
    val = _sample(pyr, offs[i], hs[L], ws[i], a, b)
    if fk > 0.0:
        val += fk * (_sample(pyr, offs[i + 1], hs[L], ws[i + 1], a, b) - val)
    return val


# atan(a) = a * P(a^2) on [0, 1] in float32, a near-minimax fit (max error 1.1e-7 rad evaluated in float32,
# 7e-5 px at W = 4096; the float32 coordinate itself is exact to 2^-24, 2.4e-4 px there). A polynomial
# instead of libm's atan2 / asin lets LLVM vectorise the coordinate loop, float32 eight lanes at a time.
# Module-level floats are compile-time constants for numba.
_F = np.float32
_C0, _C1, _C2, _C3 = _F(0.9999993443489075), _F(-0.33329862356185913), _F(0.19946575164794922), _F(-0.1390867829322815)
_C4, _C5, _C6, _C7 = _F(0.09642327576875687), _F(-0.055914171040058136), _F(0.021864276379346848), _F(-0.004054941702634096)
_HALF_PI = _F(0.5 * math.pi)
_PI = _F(math.pi)
_INV_2PI64 = 0.5 / math.pi
_INV_PI64 = 1.0 / math.pi
_TINY = _F(1e-30)


@numba.njit(inline="always", fastmath=True, cache=True)
def _atan2(y, x):  # pragma: no cover - compiled
    """atan2(y, x) in [-pi, pi] of float32 values by the polynomial above (branch-free selects)."""
    ax = abs(x)
    ay = abs(y)
    a = min(ax, ay) / max(max(ax, ay), _TINY)
    s = a * a
    p = (((((((_C7 * s + _C6) * s + _C5) * s + _C4) * s + _C3) * s + _C2) * s + _C1) * s + _C0)
    r = a * p
    r = _HALF_PI - r if ay > ax else r
    r = _PI - r if x < 0.0 else r
    return -r if y < 0.0 else r


@numba.njit(fastmath=True, cache=True)
def _coords_row(bx_, by_, bz_, p0, w, r00, r01, r02, r10, r11, r12, r20, r21, r22, ua, va, ca):  # pragma: no cover
    """Longitude phi, latitude theta (radians) and cos(theta) of a row of rotated bearings.

    All float32 (bearings, rotation and outputs): eight pixels per AVX2 instruction.
    """
    for col in range(w):
        p = p0 + col
        bx = bx_[p]
        by = by_[p]
        bz = bz_[p]
        dx = r00 * bx + r01 * by + r02 * bz
        dy = r10 * bx + r11 * by + r12 * bz
        dz = r20 * bx + r21 * by + r22 * bz
        c = math.sqrt(dx * dx + dz * dz)
        ua[col] = _atan2(dx, dz)
        va[col] = _atan2(dy, c)
        ca[col] = c


@numba.njit(inline="always", fastmath=True, cache=True)
def _sample_h(pyr, off, H, a, b):  # pragma: no cover - compiled
    """:func:`_sample` of a latitude level itself (no longitude reduction: W = 2 H), the same arithmetic."""
    return _sample(pyr, off, H, 2 * H, a, b)


@numba.njit(fastmath=True, cache=True)
def _plain_row(pyr, o0, h0, o1, h1, frac, ua, va, out):  # pragma: no cover - compiled
    """A row without longitude reductions: two latitude levels, blended by ``frac`` (0: the first alone)."""
    for col in range(ua.shape[0]):
        a = ua[col]
        b = va[col]
        v0 = _sample_h(pyr, o0[col], h0[col], a, b)
        v1 = _sample_h(pyr, o1[col], h1[col], a, b)
        out[col] = v0 + frac[col] * (v1 - v0)


@numba.njit(fastmath=True, cache=True)
def _single_row(pyr, off, H, ua, va, out):  # pragma: no cover - compiled
    """A row without longitude reductions where every pixel samples latitude level 0 alone."""
    for col in range(ua.shape[0]):
        out[col] = _sample_h(pyr, off, H, ua[col], va[col])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _render_kernel(pyr, offs, hs, ws, kmax, nk, bear, ell, lvl0, lfrac, thr, lev, plain_rows, single, R, h, w,
                   out):  # pragma: no cover
    """out[t, p] = rip-map sample of the panorama in the direction R[t] @ bear[p].

    ``lev`` holds, per pixel, the offsets and heights of its two latitude levels (``lvl0`` and the next):
    a row where no pixel needs a longitude reduction (the common case away from the poles) takes a
    straight two-sample loop (when ``plain_rows``), or a one-sample loop when ``single`` (every pixel at
    level 0 with no blend); the others the general one. All give the same values.
    """
    T = R.shape[0]
    n = T * h
    nblk = (n + _ROWS_PER_TASK - 1) // _ROWS_PER_TASK
    for blk in numba.prange(nblk):
        ua = np.empty(w, np.float32)
        va = np.empty(w, np.float32)
        ca = np.empty(w, np.float32)
        for k in range(blk * _ROWS_PER_TASK, min(n, (blk + 1) * _ROWS_PER_TASK)):
            t = k // h
            row = k - t * h
            p0 = row * w
            _coords_row(bear[0], bear[1], bear[2], p0, w, R[t, 0, 0], R[t, 0, 1], R[t, 0, 2], R[t, 1, 0],
                        R[t, 1, 1], R[t, 1, 2], R[t, 2, 0], R[t, 2, 1], R[t, 2, 2], ua, va, ca)
            plain = plain_rows
            for col in range(w if plain_rows else 0):
                if ca[col] < thr[p0 + col]:
                    plain = False
                    break
            if plain and single:
                _single_row(pyr, offs[0], hs[0], ua, va, out[t, p0:p0 + w])
                continue
            if plain:
                _plain_row(pyr, lev[0, p0:p0 + w], lev[1, p0:p0 + w], lev[2, p0:p0 + w], lev[3, p0:p0 + w],
                           lfrac[p0:p0 + w], ua, va, out[t, p0:p0 + w])
                continue
            for col in range(w):
                p = p0 + col
                a = ua[col]
                b = va[col]
                L = lvl0[p]
                f = lfrac[p]
                kx = 0.0
                c = ca[col]
                if c < thr[p]:  # columns denser than the sensor's pitch along longitude: reduce them too
                    kx = ell[p] - math.log2(max(c, 1e-300)) - (L + f) - _LON_SLACK
                val = _sample_level(pyr, offs, hs, ws, kmax, nk, L, kx, a, b)
                if f > 0.0:
                    val += f * (_sample_level(pyr, offs, hs, ws, kmax, nk, L + 1, kx, a, b) - val)
                out[t, p] = val


class RemapRenderer(Renderer):
    """Views of a panorama through a camera, by exact per-pixel rays and antialiased bilinear sampling.

    Registry ``renderers`` / ``remap``. ``RemapRenderer(config)`` or ``RemapRenderer(**config_fields)``.
    ``render`` is deterministic (each pixel is computed independently; see the module notes on precision).

    The panorama pyramid is cached by the identity of the panorama array and the camera's one level (plus a
    fingerprint of a sparse sample of its values): do not modify a panorama in place between calls and
    expect a fresh pyramid.
    """

    name = "remap"
    requires: tuple[str, ...] = ()
    Config = RemapConfig

    def __init__(self, config: RemapConfig | None = None, **kwargs: Any) -> None:
        if kwargs:
            from panoscan.config import apply_overrides

            config = apply_overrides(config or RemapConfig(), kwargs)
        self.config = config or RemapConfig()
        if self.config.max_levels < 1:
            raise PanoScanError(f"remap max_levels must be >= 1, got {self.config.max_levels}")
        if self.config.threads < 0:
            raise PanoScanError(f"remap threads must be >= 0, got {self.config.threads}")
        if not self.config.lod_spread >= 0.0:
            raise PanoScanError(f"remap lod_spread must be >= 0 (octaves), got {self.config.lod_spread}")
        self._pyramids: dict[tuple[int, float | None], tuple[Any, int, tuple[Any, ...]]] = {}
        self._tables: dict[tuple[Any, ...], tuple[tuple[np.ndarray, ...], float | None]] = {}
        self._lev_cache: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._plain_rows = True  # the two-sample loop for rows without longitude reductions (tests turn it off)

    # ------------------------------------------------------------------------------------------ caches
    @staticmethod
    def _fingerprint(arr: np.ndarray) -> int:
        h, w = arr.shape
        sub = arr[:: max(1, h // 16), :: max(1, w // 32)]
        return zlib.crc32(np.ascontiguousarray(sub).tobytes()) ^ (h << 16) ^ w

    def _pyramid(self, source: Any, pano: np.ndarray, star: float | None) -> tuple[np.ndarray, ...]:
        """The packed rip-map; with ``star`` (one level for the whole sensor) only its pre-filtered level."""
        key = (id(source), star)
        fp = self._fingerprint(pano)
        hit = self._pyramids.get(key)
        if hit is not None and hit[0]() is source and hit[1] == fp:
            return hit[2]
        check_finite(pano)
        aa = self.config.antialias
        if star is None:
            lat = build_pyramid(pano, self._max_levels())
        else:
            lv = int(math.floor(star))
            f = star - lv
            levels = build_pyramid(pano, lv + (2 if f > 0.0 else 1))
            base = levels[lv]
            if f > 0.0:
                base = ((1.0 - f) * base + f * upsample2(levels[lv + 1])).astype(np.float32)
            lat = [base]
        grid = [longitude_levels(lv, _MAX_LON_LEVELS if aa else 0) for lv in lat]
        nk = max(len(g) for g in grid)
        padded = [pad_level(lv) for g in grid for lv in g]
        sizes = np.array([lv.size for lv in padded], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        offs = np.zeros(len(lat) * nk, dtype=np.int64)
        ws = np.zeros(len(lat) * nk, dtype=np.int64)
        kmax = np.array([len(g) - 1 for g in grid], dtype=np.int64)
        i = 0
        for L, g in enumerate(grid):
            for k in range(nk):
                j = i + min(k, len(g) - 1)
                offs[L * nk + k] = starts[j]
                ws[L * nk + k] = g[min(k, len(g) - 1)].shape[1]
            i += len(g)
        flat = np.concatenate([lv.ravel() for lv in padded]).astype(np.float32)
        hs = np.array([lv.shape[0] for lv in lat], dtype=np.int64)
        packed = (flat, offs, hs, ws, kmax, nk)
        try:
            ref = weakref.ref(source)
        except TypeError:  # objects without weakref support: keep a strong reference
            ref = (lambda obj: (lambda: obj))(source)
        if len(self._pyramids) >= 4:
            self._pyramids.pop(next(iter(self._pyramids)))
        self._pyramids[key] = (ref, fp, packed)
        return packed

    def _table(self, camera: Any, H: int, n_levels: int) -> tuple[tuple[np.ndarray, ...], float | None]:
        """Per pixel: bearing, level of detail, latitude level and blend, longitude threshold; the global level.

        The global level (None: per-pixel blends) is where every pixel samples one pre-filtered level; the
        per-pixel levels are then relative to it (all 0, no blend).
        """
        cfg = self.config
        key = (camera, H, n_levels, cfg.antialias, cfg.lod_bias, cfg.lod_spread)
        hit = self._tables.get(key)
        if hit is not None:
            return hit
        bear = np.asarray(camera.bearings(), dtype=np.float64)
        h, w = bear.shape[:2]
        if (h, w) != (camera.height, camera.width):
            raise PanoScanError(f"camera bearings have shape {bear.shape}, expected ({camera.height}, "
                                f"{camera.width}, 3)")
        star = None
        if cfg.antialias:
            ell = np.log2(np.maximum(sensor_pitch(bear), 1e-12) * H / math.pi) + cfg.lod_bias
            level = np.clip(ell, 0.0, n_levels - 1)
            lo, hi = float(level.min()), float(level.max())
            mid = 0.5 * (lo + hi)
            if hi - lo <= cfg.lod_spread and _halves_exactly(H, mid):
                star = mid
                ell = ell - star
                level = np.zeros_like(ell)
            # cos(latitude) below which the columns are denser than the pitch by more than 2^_LON_SLACK
            thr = np.exp2(ell - level - _LON_SLACK)
        else:  # plain bilinear samples of the panorama itself: the one-sample loop, no pre-filter
            ell = level = thr = np.zeros((h, w))
            star = 0.0
        l0 = np.minimum(np.floor(level), n_levels - 1).astype(np.int64)
        frac = (level - l0).astype(np.float64)
        frac[l0 >= n_levels - 1] = 0.0
        table = (np.ascontiguousarray(bear.reshape(-1, 3).T, dtype=np.float32), ell.ravel().astype(np.float64), l0.ravel(),
                 frac.ravel(), thr.ravel().astype(np.float64))
        if len(self._tables) >= 8:
            self._tables.pop(next(iter(self._tables)))
        self._tables[key] = (table, star)
        return table, star

    def _levels(self, l0: np.ndarray, offs: np.ndarray, hs: np.ndarray, nk: int) -> np.ndarray:
        """Per pixel: offset and height of its latitude level and of the next one (4 x n_pixels int64)."""
        key = (id(l0), offs.tobytes(), hs.tobytes(), nk)
        hit = self._lev_cache.get(key)
        if hit is not None and hit[0] is l0:
            return hit[1]
        l1 = np.minimum(l0 + 1, len(hs) - 1)
        lev = np.stack([offs[l0 * nk], hs[l0], offs[l1 * nk], hs[l1]]).astype(np.int64)
        if len(self._lev_cache) >= 8:
            self._lev_cache.pop(next(iter(self._lev_cache)))
        self._lev_cache[key] = (l0, lev)
        return lev

    def _max_levels(self) -> int:
        return self.config.max_levels if self.config.antialias else 1

    def _n_levels(self, height: int) -> int:
        return n_pyramid_levels(height, self._max_levels())

    def one_level(self, camera: Any, height: int) -> float | None:
        """The level every pixel of ``camera`` samples on a panorama of ``height`` rows, or None.

        The level is in octaves above the panorama (pre-filtered once for the whole sensor); None means
        each pixel blends two levels at its own pitch.
        """
        return self._table(camera, int(height), self._n_levels(int(height)))[1]

    # ------------------------------------------------------------------------------------------ render
    def render(self, panorama: np.ndarray, camera: Any, rotations: np.ndarray, out: np.ndarray | None = None
               ) -> np.ndarray:
        """Render one frame per rotation.

        Args:
            panorama: H x W (W = 2H) float32 linear luminance (docs/FORMAT.md equirectangular mapping).
            camera: a :class:`panoscan.geometry.Camera`.
            rotations: ``[T, 3, 3]`` camera-to-world rotations.
            out: optional ``[T, h, w]`` C-contiguous float32 array to fill and return (a caller rendering
                chunk after chunk reuses one instead of paying a fresh array's page faults each time).

        Returns:
            ``[T, h, w]`` float32 linear luminance frames (``out`` when given).

        Raises:
            PanoScanError: bad panorama, rotations or ``out``.
        """
        pano = check_panorama(panorama, finite=False)  # the NaN / Inf scan: once, with the pyramid
        R = check_rotations(rotations)
        source = panorama if pano is panorama else getattr(panorama, "luminance", panorama)
        (bear, ell, l0, frac, thr), star = self._table(camera, pano.shape[0], self._n_levels(pano.shape[0]))
        flat, offs, hs, ws, kmax, nk = self._pyramid(source, pano, star)
        lev = self._levels(l0, offs, hs, nk)
        h, w = camera.height, camera.width
        frames = np.empty((len(R), h, w), np.float32) if out is None else check_out(out, (len(R), h, w))
        if len(R) == 0:
            return frames
        flat_out = frames.reshape(len(R), h * w)
        previous = numba.get_num_threads()
        if self.config.threads:
            numba.set_num_threads(min(self.config.threads, numba.config.NUMBA_NUM_THREADS))
        try:
            _render_kernel(flat, offs, hs, ws, kmax, nk, bear, ell, l0, frac, thr, lev, self._plain_rows,
                           star is not None, R.astype(np.float32), h, w, flat_out)
        finally:
            if self.config.threads:
                numba.set_num_threads(previous)
        return frames
