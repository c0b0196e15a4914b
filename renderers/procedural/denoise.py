"""Edge-aware filtering of the noisy (indirect and sky) light of a procedural render, and its upsampling.

The filtered quantity is the demodulated light ``rest / albedo`` (irradiance-like, free of texture), so
texture detail is never blurred: it comes back when multiplying by the full-resolution albedo. The filter
is an edge-avoiding a-trous wavelet (five 5 x 5 passes with holes, steps 1..16, as in SVGF, Schied et
al. 2017) whose weights stop at

- normals: ``max(0, n_p . n_q) ** sigma_normal``,
- planes: the distance of q's position from p's tangent plane, relative to the pixel footprint at p,
- light: the luminance difference relative to the local noise (standard deviation estimated from two
  independent half renders), so real light edges (lamp shadows, occlusion) survive where they stand out
  of the noise.

Columns wrap (the panorama is periodic in longitude); rows clamp. Pixels without a hit (sky) are left
alone. :func:`upsample` is a joint bilateral upsampling of the filtered light to the full-resolution
guides (normal and plane weights on the 4 x 4 nearest low-resolution pixels). All kernels are numba
``prange`` loops over rows: deterministic (every output pixel is a fixed sum), threads as numba is set.
"""

from __future__ import annotations

import numba
import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["atrous", "upsample", "luminance_variance"]

_KERNEL = np.array([1.0 / 16, 1.0 / 4, 3.0 / 8, 1.0 / 4, 1.0 / 16], np.float32)


@numba.njit(inline="always")
def _pow2k(x: float, k: int) -> float:
    for _ in range(k):
        x = x * x
    return x


@numba.njit(parallel=True, cache=True, error_model="numpy", fastmath=False)
def _atrous_step(irr: np.ndarray, var: np.ndarray, nrm: np.ndarray, pos: np.ndarray, alb: np.ndarray,
                 valid: np.ndarray, step: int, log2_sigma_n: int, sigma_p: float, sigma_l: float, sigma_a: float,
                 pix: float,
                 kern: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = valid.shape
    out = irr.copy()
    vout = var.copy()
    lum = np.empty((h, w), np.float32)
    for i in numba.prange(h):
        for j in range(w):
            lum[i, j] = 0.2126 * irr[i, j, 0] + 0.7152 * irr[i, j, 1] + 0.0722 * irr[i, j, 2]
    cols = np.empty((w, 5), np.int64)
    for j in range(w):
        for dj in range(5):
            c = j + (dj - 2) * step
            cols[j, dj] = c % w  # numba's integer % is Python's: never negative
    for i in numba.prange(h):
        rows = np.empty(5, np.int64)
        for di in range(5):
            rows[di] = min(max(i + (di - 2) * step, 0), h - 1)
        for j in range(w):
            if not valid[i, j]:
                continue
            lp = lum[i, j]
            inv_l = 1.0 / (sigma_l * np.sqrt(max(var[i, j], 0.0)) + 1e-4 * (abs(lp) + 1e-6))
            n0, n1, n2 = nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2]
            p0, p1, p2 = pos[i, j, 0], pos[i, j, 1], pos[i, j, 2]
            c0, c1, c2 = alb[i, j, 0], alb[i, j, 1], alb[i, j, 2]
            rp = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
            inv_p = 1.0 / (sigma_p * rp * pix * step + 1e-6)
            ws = 0.0
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            av = 0.0
            for di in range(5):
                ii = rows[di]
                kd = kern[di]
                for dj in range(5):
                    jj = cols[j, dj]
                    if not valid[ii, jj]:
                        continue
                    dn = n0 * nrm[ii, jj, 0] + n1 * nrm[ii, jj, 1] + n2 * nrm[ii, jj, 2]
                    if dn <= 0.0:
                        continue
                    dpl = abs(n0 * (pos[ii, jj, 0] - p0) + n1 * (pos[ii, jj, 1] - p1) + n2 * (pos[ii, jj, 2] - p2))
                    da = (abs(c0 - alb[ii, jj, 0]) + abs(c1 - alb[ii, jj, 1]) + abs(c2 - alb[ii, jj, 2])) / \
                        (c0 + c1 + c2 + alb[ii, jj, 0] + alb[ii, jj, 1] + alb[ii, jj, 2] + 0.03)
                    e = dpl * inv_p + abs(lp - lum[ii, jj]) * inv_l + da / sigma_a
                    if e > 12.0:
                        continue
                    wt = kd * kern[dj] * _pow2k(dn, log2_sigma_n) * np.exp(-e)
                    ws += wt
                    a0 += wt * irr[ii, jj, 0]
                    a1 += wt * irr[ii, jj, 1]
                    a2 += wt * irr[ii, jj, 2]
                    av += wt * wt * var[ii, jj]
            if ws > 0.0:
                out[i, j, 0] = a0 / ws
                out[i, j, 1] = a1 / ws
                out[i, j, 2] = a2 / ws
                vout[i, j] = av / (ws * ws)
    return out, vout


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _box_var(var: np.ndarray, valid: np.ndarray, r: int) -> np.ndarray:
    h, w = valid.shape
    out = var.copy()
    for i in numba.prange(h):
        for j in range(w):
            if not valid[i, j]:
                continue
            s = 0.0
            n = 0
            for ii in range(max(i - r, 0), min(i + r + 1, h)):
                for dj in range(-r, r + 1):
                    jj = (j + dj + w) % w
                    if valid[ii, jj]:
                        s += var[ii, jj]
                        n += 1
            out[i, j] = s / n
    return out


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _upsample(lo: np.ndarray, lo_n: np.ndarray, lo_p: np.ndarray, lo_a: np.ndarray, lo_valid: np.ndarray,
              hi_n: np.ndarray, hi_p: np.ndarray, hi_a: np.ndarray, hi_valid: np.ndarray, log2_sigma_n: int,
              sigma_p: float, sigma_a: float, pix_lo: float, row0: int, full_h: int) -> np.ndarray:
    hh, wh = hi_valid.shape
    hl, wl = lo_valid.shape
    f = hl / full_h
    out = np.zeros((hh, wh, 3), np.float32)
    for i in numba.prange(hh):
        y = (row0 + i + 0.5) * f - 0.5
        i0 = int(np.floor(y))
        fy = y - i0
        for j in range(wh):
            if not hi_valid[i, j]:
                continue
            x = (j + 0.5) * f - 0.5
            j0 = int(np.floor(x))
            fx = x - j0
            n0, n1, n2 = hi_n[i, j, 0], hi_n[i, j, 1], hi_n[i, j, 2]
            p0, p1, p2 = hi_p[i, j, 0], hi_p[i, j, 1], hi_p[i, j, 2]
            c0, c1, c2 = hi_a[i, j, 0], hi_a[i, j, 1], hi_a[i, j, 2]
            inv_p = 1.0 / (sigma_p * np.sqrt(p0 * p0 + p1 * p1 + p2 * p2) * pix_lo + 1e-6)
            ws = 0.0
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            best = -1.0
            bi = 0
            bj = 0
            # bilinear support first (2 x 2), then the ring around it if nothing there matches
            for ring in range(2):
                lo_k = 0 if ring == 0 else -1
                hi_k = 2 if ring == 0 else 3
                for di in range(lo_k, hi_k):
                    ii = min(max(i0 + di, 0), hl - 1)
                    wy = (1.0 - fy) if di == 0 else (fy if di == 1 else 0.25)
                    for dj in range(lo_k, hi_k):
                        if ring == 1 and 0 <= di <= 1 and 0 <= dj <= 1:
                            continue
                        jj = (j0 + dj + wl) % wl
                        if not lo_valid[ii, jj]:
                            continue
                        dn = n0 * lo_n[ii, jj, 0] + n1 * lo_n[ii, jj, 1] + n2 * lo_n[ii, jj, 2]
                        if dn <= 0.0:
                            continue
                        dpl = abs(n0 * (lo_p[ii, jj, 0] - p0) + n1 * (lo_p[ii, jj, 1] - p1) +
                                  n2 * (lo_p[ii, jj, 2] - p2))
                        da = (abs(c0 - lo_a[ii, jj, 0]) + abs(c1 - lo_a[ii, jj, 1]) + abs(c2 - lo_a[ii, jj, 2])) / \
                            (c0 + c1 + c2 + lo_a[ii, jj, 0] + lo_a[ii, jj, 1] + lo_a[ii, jj, 2] + 0.03)
                        g = _pow2k(dn, log2_sigma_n) * np.exp(-min(dpl * inv_p + da / sigma_a, 30.0))
                        wx = (1.0 - fx) if dj == 0 else (fx if dj == 1 else 0.25)
                        wt = wx * wy * g
                        if g > best:
                            best = g
                            bi = ii
                            bj = jj
                        ws += wt
                        a0 += wt * lo[ii, jj, 0]
                        a1 += wt * lo[ii, jj, 1]
                        a2 += wt * lo[ii, jj, 2]
                if ws > 1e-3:
                    break
            if ws > 1e-3:
                out[i, j, 0] = a0 / ws
                out[i, j, 1] = a1 / ws
                out[i, j, 2] = a2 / ws
            elif best >= 0.0:
                out[i, j, 0] = lo[bi, bj, 0]
                out[i, j, 1] = lo[bi, bj, 1]
                out[i, j, 2] = lo[bi, bj, 2]
    return out


def _log2(sigma: float) -> int:
    """The normal weight is ``dot ** sigma`` with sigma a power of two (computed by squaring)."""
    return max(0, int(round(np.log2(max(float(sigma), 1.0)))))


def luminance_variance(a: np.ndarray, b: np.ndarray, valid: np.ndarray, radius: int = 2) -> np.ndarray:
    """Variance of the mean of two independent half renders ``a``, ``b`` (luminance), box-smoothed."""
    w = np.array([0.2126, 0.7152, 0.0722], np.float32)
    d = (np.asarray(a, np.float32) - np.asarray(b, np.float32)) @ w
    var = np.ascontiguousarray(0.25 * d * d, dtype=np.float32)
    return _box_var(var, np.ascontiguousarray(valid), int(radius))


def atrous(irr: np.ndarray, var: np.ndarray, normal: np.ndarray, position: np.ndarray, albedo: np.ndarray,
           valid: np.ndarray, *, iterations: int = 5, sigma_normal: float = 64.0, sigma_plane: float = 1.0,
           sigma_light: float = 8.0, sigma_albedo: float = 0.1) -> np.ndarray:
    """Edge-avoiding a-trous filtering of ``irr`` (``H x W x 3``), see the module docstring.

    Args:
        irr: demodulated light to filter (not modified).
        var: per-pixel variance of its luminance (noise of the estimate).
        normal: unit shading normals of the first hits.
        position: first-hit positions (camera at the origin).
        albedo: first-hit albedo (material edges: glass next to wall).
        valid: where a ray hit geometry; other pixels pass through.
        iterations: passes (steps 1, 2, 4, ...).
        sigma_normal: exponent of the normal weight.
        sigma_plane: tolerated tangent-plane distance in pixel footprints.
        sigma_light: tolerated luminance difference in local standard deviations.
        sigma_albedo: tolerated relative albedo difference (L1 over the sum).
    """
    h = valid.shape[0]
    out = np.ascontiguousarray(irr, dtype=np.float32)
    v = np.ascontiguousarray(var, dtype=np.float32)
    n = np.ascontiguousarray(normal, dtype=np.float32)
    p = np.ascontiguousarray(position, dtype=np.float32)
    a = np.ascontiguousarray(albedo, dtype=np.float32)
    m = np.ascontiguousarray(valid, dtype=np.bool_)
    for it in range(int(iterations)):
        out, v = _atrous_step(out, v, n, p, a, m, 1 << it, _log2(sigma_normal), float(sigma_plane),
                              float(sigma_light), float(sigma_albedo), float(np.pi / h), _KERNEL)
    return out


def upsample(lo: np.ndarray, lo_normal: np.ndarray, lo_position: np.ndarray, lo_albedo: np.ndarray,
             lo_valid: np.ndarray, hi_normal: np.ndarray, hi_position: np.ndarray, hi_albedo: np.ndarray,
             hi_valid: np.ndarray, *, sigma_normal: float = 32.0, sigma_plane: float = 1.5,
             sigma_albedo: float = 0.1, row0: int = 0, full_height: int | None = None) -> np.ndarray:
    """Joint bilateral upsampling of ``lo`` (``h x w x 3``) to the grid of the ``hi_*`` guides (an integer factor).

    The ``hi_*`` guides may be a row band: rows ``row0 ..`` of a ``full_height``-row panorama (default: the
    guides' own rows); each output pixel depends only on its own guides, so bands give the full result's rows.
    """
    full_h = int(hi_valid.shape[0] if full_height is None else full_height)
    if row0 < 0 or row0 + hi_valid.shape[0] > full_h:
        raise PanoScanError(f"upsample: rows {row0}..{row0 + hi_valid.shape[0]} outside the {full_h}-row panorama")
    c = np.ascontiguousarray
    f32 = np.float32
    return _upsample(c(lo, dtype=f32), c(lo_normal, dtype=f32), c(lo_position, dtype=f32),
                     c(lo_albedo, dtype=f32), c(lo_valid, dtype=np.bool_), c(hi_normal, dtype=f32),
                     c(hi_position, dtype=f32), c(hi_albedo, dtype=f32), c(hi_valid, dtype=np.bool_),
                     _log2(sigma_normal), float(sigma_plane), float(sigma_albedo), float(np.pi / lo_valid.shape[0]),
                     int(row0), full_h)
