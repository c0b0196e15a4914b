"""Numba kernels of EPBA / EMBA: projection, residuals, Jacobian products and the EMBA Schur complement.

Pure functions on arrays (no state, inputs never written). Conventions:

- Panorama coordinates are in *pixel-index space*: ``uu = u - 0.5``, ``vv = v - 0.5`` with (u, v) the
  docs/FORMAT.md equirectangular coordinates, so pixel (i, j) has its centre at (uu, vv) = (j, i). Columns
  wrap around (longitude is periodic), rows do not.
- An event's world direction is ``x = R_b f`` (``f`` its pixel's unit bearing, ``R_b`` its mini-batch's
  rotation). A left perturbation ``R_b <- Exp(theta) R_b`` moves it by ``dx = -[x]_x theta``, so
  ``dp/dtheta = J_pi(x) (-[x]_x)`` with ``J_pi`` the 2 x 3 Jacobian of the equirectangular projection.
- The map vector of the linear solvers holds the *active* pixels only; ``act`` [H, W] gives each pixel's
  index in it (-1: not a variable). Rotation vectors hold 3 entries per *free* knot; ``kvar`` [K] gives a
  knot's first index (-1: fixed, e.g. the first knot, the gauge).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["project", "epba_linearise", "epba_pairs", "epba_apply", "epba_diag", "emba_pairs", "emba_schur",
           "emba_backsub", "nearest_counts"]

_TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, fastmath=False)
def project(bear: np.ndarray, pix: np.ndarray, Rb: np.ndarray, batch: int, H: int, W: int,
            uv: np.ndarray, Jp: np.ndarray) -> None:
    """Pixel-index coordinates ``uv [N, 2]`` and ``Jp [N, 2, 3] = dp/dtheta`` of every event (written)."""
    su = W / _TWO_PI
    sv = H / math.pi
    for k in range(pix.shape[0]):
        b = k // batch
        f0, f1, f2 = bear[pix[k], 0], bear[pix[k], 1], bear[pix[k], 2]
        x0 = Rb[b, 0, 0] * f0 + Rb[b, 0, 1] * f1 + Rb[b, 0, 2] * f2
        x1 = Rb[b, 1, 0] * f0 + Rb[b, 1, 1] * f1 + Rb[b, 1, 2] * f2
        x2 = Rb[b, 2, 0] * f0 + Rb[b, 2, 1] * f1 + Rb[b, 2, 2] * f2
        rho2 = x0 * x0 + x2 * x2
        rho = math.sqrt(rho2)
        r2 = rho2 + x1 * x1
        phi = math.atan2(x0, x2)
        if phi <= -math.pi:
            phi = math.pi
        th = math.atan2(x1, rho)
        uv[k, 0] = (phi / _TWO_PI + 0.5) * W - 0.5
        uv[k, 1] = (th / math.pi + 0.5) * H - 0.5
        # d(u, v)/dx
        du0 = su * x2 / rho2
        du2 = -su * x0 / rho2
        dv0 = -sv * x0 * x1 / (rho * r2)
        dv1 = sv * rho / r2
        dv2 = -sv * x2 * x1 / (rho * r2)
        # times -[x]_x = [[0, x2, -x1], [-x2, 0, x0], [x1, -x0, 0]]
        Jp[k, 0, 0] = du2 * x1
        Jp[k, 0, 1] = du0 * x2 - du2 * x0
        Jp[k, 0, 2] = -du0 * x1
        Jp[k, 1, 0] = -dv1 * x2 + dv2 * x1
        Jp[k, 1, 1] = dv0 * x2 - dv2 * x0
        Jp[k, 1, 2] = -dv0 * x1 + dv1 * x0


@nb.njit(cache=True)
def nearest_counts(uv: np.ndarray, H: int, W: int) -> np.ndarray:
    """Events per panorama pixel at their nearest pixel, [H, W] int64."""
    out = np.zeros((H, W), dtype=np.int64)
    for k in range(uv.shape[0]):
        i = int(math.floor(uv[k, 1] + 0.5))
        if i < 0 or i >= H:
            continue
        j = int(math.floor(uv[k, 0] + 0.5)) % W
        out[i, j] += 1
    return out


# ------------------------------------------------------------------------------------------------ EPBA
@nb.njit(cache=True)
def epba_linearise(uv: np.ndarray, Jp: np.ndarray, M: np.ndarray, act: np.ndarray, base: np.ndarray,
                   frac: np.ndarray, val: np.ndarray, g: np.ndarray) -> None:
    """Bilinear value, gradient and footprint of every event on the map (all outputs written).

    ``val`` = M(p), ``g = grad M . Jp`` (1 x 3: the gradient chained to the batch rotation), ``base`` the
    top-left corner (flat ``i0 * W + j0``; -1 when a corner is outside or inactive), ``frac`` the fractions.
    """
    H, W = M.shape
    for k in range(uv.shape[0]):
        fu = uv[k, 0]
        fv = uv[k, 1]
        j0f = math.floor(fu)
        i0 = int(math.floor(fv))
        a = fu - j0f
        bb = fv - i0
        j0 = int(j0f) % W
        j1 = (j0 + 1) % W
        if i0 < 0 or i0 + 1 >= H or act[i0, j0] < 0 or act[i0, j1] < 0 or act[i0 + 1, j0] < 0 \
                or act[i0 + 1, j1] < 0:
            base[k] = -1
            val[k] = 0.0
            g[k, 0] = 0.0
            g[k, 1] = 0.0
            g[k, 2] = 0.0
            frac[k, 0] = a
            frac[k, 1] = bb
            continue
        m00 = M[i0, j0]
        m01 = M[i0, j1]
        m10 = M[i0 + 1, j0]
        m11 = M[i0 + 1, j1]
        base[k] = i0 * W + j0
        frac[k, 0] = a
        frac[k, 1] = bb
        val[k] = (1 - bb) * ((1 - a) * m00 + a * m01) + bb * ((1 - a) * m10 + a * m11)
        gu = (1 - bb) * (m01 - m00) + bb * (m11 - m10)
        gv = (1 - a) * (m10 - m00) + a * (m11 - m01)
        for c in range(3):
            g[k, c] = gu * Jp[k, 0, c] + gv * Jp[k, 1, c]


@nb.njit(cache=True)
def epba_pairs(prev: np.ndarray, base: np.ndarray, uv: np.ndarray, W: int, gate: float) -> np.ndarray:
    """Indices k of the valid pairs (k, prev[k]): both ends inside the active map, ``|dp| <= gate``."""
    out = np.empty(prev.shape[0], dtype=np.int64)
    n = 0
    g2 = gate * gate
    for k in range(prev.shape[0]):
        j = prev[k]
        if j < 0 or base[k] < 0 or base[j] < 0:
            continue
        du = uv[k, 0] - uv[j, 0]
        du = (du + 0.5 * W) % W - 0.5 * W
        dv = uv[k, 1] - uv[j, 1]
        if du * du + dv * dv > g2:
            continue
        out[n] = k
        n += 1
    return out[:n]


@nb.njit(cache=True)
def _corners(base: int, W: int, j: np.ndarray) -> None:
    i0 = base // W
    j0 = base - i0 * W
    j1 = (j0 + 1) % W
    j[0] = base
    j[1] = i0 * W + j1
    j[2] = base + W
    j[3] = (i0 + 1) * W + j1


@nb.njit(cache=True)
def epba_apply(pairs: np.ndarray, prev: np.ndarray, wts: np.ndarray, base: np.ndarray, frac: np.ndarray,
               g: np.ndarray, batch: int, W: int, theta: np.ndarray, vmap: np.ndarray,
               out_map: np.ndarray, out_b: np.ndarray, y_in: np.ndarray, mode: int) -> None:
    """Products with the EPBA Jacobian ``J`` (rows = valid pairs, columns = batch rotations and map pixels).

    ``mode`` 0: ``y = J v`` written into ``y_in`` (v = per-batch ``theta`` [B, 3] and full-grid ``vmap``);
    1: ``J^T y`` of a given ``y_in`` accumulated into ``out_b`` [B, 3] and ``out_map`` (full grid);
    2: ``J^T diag(w) J v`` (the Gauss-Newton matvec) accumulated into ``out_b`` / ``out_map``.
    A pair's row is the event row of k minus the event row of prev[k]: bilinear weights on the map and
    ``g`` on the batch rotation.
    """
    cj = np.empty(4, dtype=np.int64)
    for q in range(pairs.shape[0]):
        k = pairs[q]
        e = prev[k]
        if mode == 1:
            y = y_in[q]
        else:
            z = 0.0
            for side in range(2):
                ev = k if side == 0 else e
                sg = 1.0 if side == 0 else -1.0
                _corners(base[ev], W, cj)
                a = frac[ev, 0]
                bb = frac[ev, 1]
                zz = ((1 - bb) * ((1 - a) * vmap[cj[0]] + a * vmap[cj[1]])
                      + bb * ((1 - a) * vmap[cj[2]] + a * vmap[cj[3]]))
                b = ev // batch
                zz += g[ev, 0] * theta[b, 0] + g[ev, 1] * theta[b, 1] + g[ev, 2] * theta[b, 2]
                z += sg * zz
            if mode == 0:
                y_in[q] = z
                continue
            y = wts[q] * z
        for side in range(2):
            ev = k if side == 0 else e
            yy = y if side == 0 else -y
            _corners(base[ev], W, cj)
            a = frac[ev, 0]
            bb = frac[ev, 1]
            out_map[cj[0]] += yy * (1 - bb) * (1 - a)
            out_map[cj[1]] += yy * (1 - bb) * a
            out_map[cj[2]] += yy * bb * (1 - a)
            out_map[cj[3]] += yy * bb * a
            b = ev // batch
            out_b[b, 0] += yy * g[ev, 0]
            out_b[b, 1] += yy * g[ev, 1]
            out_b[b, 2] += yy * g[ev, 2]


@nb.njit(cache=True)
def _knot_rows(k: int, e: int, batch: int, seg: np.ndarray, A: np.ndarray, B: np.ndarray,
               gk: np.ndarray, gp: np.ndarray, kid: np.ndarray, rows: np.ndarray) -> int:
    """Knot-level rotation row of a pair: up to 4 knots (merged), ``rows[m] = d r / d delta_kid[m]``.

    The pair's residual depends on the batch rotations of k (with gradient ``gk``) and of e (``gp``),
    each spread over its two knots by the spline matrices A, B. Returns the number of distinct knots.
    """
    n = 0
    for side in range(2):
        b = (k if side == 0 else e) // batch
        gg = gk if side == 0 else gp
        for w in range(2):
            knot = seg[b] + w
            Mx = A if w == 0 else B
            r0 = gg[0] * Mx[b, 0, 0] + gg[1] * Mx[b, 1, 0] + gg[2] * Mx[b, 2, 0]
            r1 = gg[0] * Mx[b, 0, 1] + gg[1] * Mx[b, 1, 1] + gg[2] * Mx[b, 2, 1]
            r2 = gg[0] * Mx[b, 0, 2] + gg[1] * Mx[b, 1, 2] + gg[2] * Mx[b, 2, 2]
            m = -1
            for t in range(n):
                if kid[t] == knot:
                    m = t
            if m < 0:
                m = n
                kid[m] = knot
                rows[m, 0] = 0.0
                rows[m, 1] = 0.0
                rows[m, 2] = 0.0
                n += 1
            rows[m, 0] += r0
            rows[m, 1] += r1
            rows[m, 2] += r2
    return n


@nb.njit(cache=True)
def epba_diag(pairs: np.ndarray, prev: np.ndarray, wts: np.ndarray, base: np.ndarray, frac: np.ndarray,
              g: np.ndarray, batch: int, W: int, seg: np.ndarray, A: np.ndarray, B: np.ndarray,
              diag_map: np.ndarray, blocks: np.ndarray) -> None:
    """Block diagonal of ``J^T diag(w) J`` (accumulated).

    Map pixels into ``diag_map`` (full grid) and 3 x 3 blocks per knot into ``blocks`` [K, 3, 3]; duplicate
    corners / knots of a row are merged first.
    """
    cj = np.empty(4, dtype=np.int64)
    ids = np.empty(8, dtype=np.int64)
    cf = np.empty(8)
    kid = np.empty(4, dtype=np.int64)
    rows = np.empty((4, 3))
    gk = np.empty(3)
    gp = np.empty(3)
    for q in range(pairs.shape[0]):
        k = pairs[q]
        e = prev[k]
        w = wts[q]
        n = 0
        for side in range(2):
            ev = k if side == 0 else e
            sg = 1.0 if side == 0 else -1.0
            _corners(base[ev], W, cj)
            a = frac[ev, 0]
            bb = frac[ev, 1]
            ws = ((1 - bb) * (1 - a), (1 - bb) * a, bb * (1 - a), bb * a)
            for c in range(4):
                m = -1
                for t in range(n):
                    if ids[t] == cj[c]:
                        m = t
                if m < 0:
                    m = n
                    ids[m] = cj[c]
                    cf[m] = 0.0
                    n += 1
                cf[m] += sg * ws[c]
        for t in range(n):
            diag_map[ids[t]] += w * cf[t] * cf[t]
        for c in range(3):
            gk[c] = g[k, c]
            gp[c] = -g[e, c]
        nk = _knot_rows(k, e, batch, seg, A, B, gk, gp, kid, rows)
        for t in range(nk):
            for r in range(3):
                for c in range(3):
                    blocks[kid[t], r, c] += w * rows[t, r] * rows[t, c]


# ------------------------------------------------------------------------------------------------ EMBA
@nb.njit(cache=True)
def emba_pairs(prev: np.ndarray, s: np.ndarray, C: float, uv: np.ndarray, Jp: np.ndarray, G: np.ndarray,
               act: np.ndarray, gate: float) -> tuple:
    """EMBA residuals ``e_k = s_k C - G(n_k) . dp_k`` of the valid pairs, with their Jacobians.

    Valid: n_k (the nearest pixel of p_k) is active and ``|dp| <= gate``.

    Returns:
        (k [P], pixel var id n [P], e [P], dp [P, 2], gk [P, 3] = de/dtheta_{b(k)}, gp [P, 3] = de/dtheta_{b(prev)}).
    """
    H, W = act.shape
    N = prev.shape[0]
    ks = np.empty(N, dtype=np.int64)
    nn = np.empty(N, dtype=np.int64)
    ee = np.empty(N)
    dps = np.empty((N, 2))
    gks = np.empty((N, 3))
    gps = np.empty((N, 3))
    m = 0
    g2 = gate * gate
    for k in range(N):
        j = prev[k]
        if j < 0:
            continue
        i = int(math.floor(uv[k, 1] + 0.5))
        if i < 0 or i >= H:
            continue
        jj = int(math.floor(uv[k, 0] + 0.5)) % W
        if act[i, jj] < 0:
            continue
        du = uv[k, 0] - uv[j, 0]
        du = (du + 0.5 * W) % W - 0.5 * W
        dv = uv[k, 1] - uv[j, 1]
        if du * du + dv * dv > g2:
            continue
        gu = G[i, jj, 0]
        gv = G[i, jj, 1]
        ks[m] = k
        nn[m] = act[i, jj]
        ee[m] = s[k] * C - (gu * du + gv * dv)
        dps[m, 0] = du
        dps[m, 1] = dv
        for c in range(3):
            gks[m, c] = -(gu * Jp[k, 0, c] + gv * Jp[k, 1, c])
            gps[m, c] = gu * Jp[j, 0, c] + gv * Jp[j, 1, c]
        m += 1
    return ks[:m], nn[:m], ee[:m], dps[:m], gks[:m], gps[:m]


@nb.njit(cache=True)
def emba_schur(order: np.ndarray, starts: np.ndarray, ks: np.ndarray, prev: np.ndarray, nn: np.ndarray,
               ee: np.ndarray, wts: np.ndarray, dps: np.ndarray, gks: np.ndarray, gps: np.ndarray, batch: int,
               seg: np.ndarray, A: np.ndarray, B: np.ndarray, kvar: np.ndarray, nr: int, Gv: np.ndarray,
               alpha: float, lam: float) -> tuple:
    """Reduced (Schur) system of one damped EMBA LM step.

    Normal equations ``[[H_RR, H_RG], [H_GR, H_GG]] [dR; dG] = -[g_R; g_G]`` with the 2 x 2 blocks
    ``H_nn = sum w dp dp^T + alpha I`` per active pixel; Marquardt damping ``H <- H + lam diag(H)``. The
    pixels are eliminated one by one (pairs grouped by pixel: ``order`` sorts them, ``starts`` [n_act + 1]):
    ``S = H_RR - sum_n H_Rn H_nn^-1 H_nR``, ``b = g_R - sum_n H_Rn H_nn^-1 g_n``.

    Returns:
        (S [nr, nr], b [nr], Hinv [n_act, 2, 2], gG [n_act, 2]).
    """
    n_act = starts.shape[0] - 1
    S = np.zeros((nr, nr))
    b = np.zeros(nr)
    Hinv = np.zeros((n_act, 2, 2))
    gG = np.zeros((n_act, 2))
    buf = np.zeros((nr, 2))
    touched = np.zeros(nr, dtype=np.bool_)
    tl = np.empty(nr, dtype=np.int64)
    kid = np.empty(4, dtype=np.int64)
    rows = np.empty((4, 3))
    gk = np.empty(3)
    gp = np.empty(3)
    vid = np.empty(12, dtype=np.int64)
    vr = np.empty(12)
    for n in range(n_act):
        h00 = alpha
        h01 = 0.0
        h11 = alpha
        g0 = alpha * Gv[n, 0]
        g1 = alpha * Gv[n, 1]
        nt = 0
        for q0 in range(starts[n], starts[n + 1]):
            q = order[q0]
            k = ks[q]
            w = wts[q]
            e = ee[q]
            d0 = -dps[q, 0]  # de/dG
            d1 = -dps[q, 1]
            h00 += w * d0 * d0
            h01 += w * d0 * d1
            h11 += w * d1 * d1
            g0 += w * d0 * e
            g1 += w * d1 * e
            for c in range(3):
                gk[c] = gks[q, c]
                gp[c] = gps[q, c]
            nk = _knot_rows(k, prev[k], batch, seg, A, B, gk, gp, kid, rows)
            nv = 0
            for t in range(nk):
                o = kvar[kid[t]]
                if o < 0:
                    continue
                for c in range(3):
                    vid[nv] = o + c
                    vr[nv] = rows[t, c]
                    nv += 1
            for x in range(nv):
                ix = vid[x]
                b[ix] += w * vr[x] * e
                for y in range(nv):
                    S[ix, vid[y]] += w * vr[x] * vr[y]
                buf[ix, 0] += w * vr[x] * d0
                buf[ix, 1] += w * vr[x] * d1
                if not touched[ix]:
                    touched[ix] = True
                    tl[nt] = ix
                    nt += 1
        h00 *= 1.0 + lam
        h11 *= 1.0 + lam
        det = h00 * h11 - h01 * h01
        i00 = h11 / det
        i11 = h00 / det
        i01 = -h01 / det
        Hinv[n, 0, 0] = i00
        Hinv[n, 0, 1] = i01
        Hinv[n, 1, 0] = i01
        Hinv[n, 1, 1] = i11
        gG[n, 0] = g0
        gG[n, 1] = g1
        for x in range(nt):
            ix = tl[x]
            p0 = buf[ix, 0] * i00 + buf[ix, 1] * i01
            p1 = buf[ix, 0] * i01 + buf[ix, 1] * i11
            b[ix] -= p0 * g0 + p1 * g1
            for y in range(nt):
                iy = tl[y]
                S[ix, iy] -= p0 * buf[iy, 0] + p1 * buf[iy, 1]
        for x in range(nt):
            ix = tl[x]
            buf[ix, 0] = 0.0
            buf[ix, 1] = 0.0
            touched[ix] = False
    return S, b, Hinv, gG


@nb.njit(cache=True)
def emba_hrr_diag(ks: np.ndarray, prev: np.ndarray, wts: np.ndarray, gks: np.ndarray, gps: np.ndarray,
                  batch: int, seg: np.ndarray, A: np.ndarray, B: np.ndarray, kvar: np.ndarray, nr: int
                  ) -> np.ndarray:
    """Diagonal of ``H_RR`` (for the Marquardt damping of the rotations)."""
    d = np.zeros(nr)
    kid = np.empty(4, dtype=np.int64)
    rows = np.empty((4, 3))
    gk = np.empty(3)
    gp = np.empty(3)
    for q in range(ks.shape[0]):
        for c in range(3):
            gk[c] = gks[q, c]
            gp[c] = gps[q, c]
        nk = _knot_rows(ks[q], prev[ks[q]], batch, seg, A, B, gk, gp, kid, rows)
        for t in range(nk):
            o = kvar[kid[t]]
            if o < 0:
                continue
            for c in range(3):
                d[o + c] += wts[q] * rows[t, c] * rows[t, c]
    return d


@nb.njit(cache=True)
def emba_backsub(ks: np.ndarray, prev: np.ndarray, nn: np.ndarray, wts: np.ndarray, dps: np.ndarray,
                 gks: np.ndarray, gps: np.ndarray, batch: int, seg: np.ndarray, A: np.ndarray, B: np.ndarray,
                 kvar: np.ndarray, dR: np.ndarray, Hinv: np.ndarray, gG: np.ndarray) -> np.ndarray:
    """Map step ``dG_n = -H_nn^-1 (g_n + H_nR dR)`` of every active pixel, [n_act, 2]."""
    n_act = Hinv.shape[0]
    t = gG.copy()
    kid = np.empty(4, dtype=np.int64)
    rows = np.empty((4, 3))
    gk = np.empty(3)
    gp = np.empty(3)
    for q in range(ks.shape[0]):
        for c in range(3):
            gk[c] = gks[q, c]
            gp[c] = gps[q, c]
        nk = _knot_rows(ks[q], prev[ks[q]], batch, seg, A, B, gk, gp, kid, rows)
        z = 0.0
        for m in range(nk):
            o = kvar[kid[m]]
            if o < 0:
                continue
            z += rows[m, 0] * dR[o] + rows[m, 1] * dR[o + 1] + rows[m, 2] * dR[o + 2]
        n = nn[q]
        t[n, 0] += wts[q] * (-dps[q, 0]) * z
        t[n, 1] += wts[q] * (-dps[q, 1]) * z
    out = np.empty((n_act, 2))
    for n in range(n_act):
        out[n, 0] = -(Hinv[n, 0, 0] * t[n, 0] + Hinv[n, 0, 1] * t[n, 1])
        out[n, 1] = -(Hinv[n, 1, 0] * t[n, 0] + Hinv[n, 1, 1] * t[n, 1])
    return out


@nb.njit(cache=True)
def epba_gn_matvec(x: np.ndarray, nr: int, kvar: np.ndarray, act_flat: np.ndarray, seg: np.ndarray, A: np.ndarray,
                   B: np.ndarray, pairs: np.ndarray, prev: np.ndarray, wts: np.ndarray, base: np.ndarray,
                   frac: np.ndarray, g: np.ndarray, batch: int, W: int, HW: int) -> np.ndarray:
    """``J^T diag(w) J x`` in the solver's variables (free knots' 3-vectors, then the active pixels).

    The knot vector is spread to the batches (``theta_b = A_b v_i + B_b v_{i+1}``), the map vector to the full
    grid, :func:`epba_apply` (mode 2) does the pairs, and the adjoints gather back.
    """
    n_knots = kvar.shape[0]
    nbat = A.shape[0]
    vk = np.zeros((n_knots, 3))
    if nr > 0:
        for kn in range(n_knots):
            o = kvar[kn]
            if o >= 0:
                vk[kn, 0] = x[o]
                vk[kn, 1] = x[o + 1]
                vk[kn, 2] = x[o + 2]
    theta = np.zeros((nbat, 3))
    if nr > 0:
        for b in range(nbat):
            i = seg[b]
            for r in range(3):
                theta[b, r] = (A[b, r, 0] * vk[i, 0] + A[b, r, 1] * vk[i, 1] + A[b, r, 2] * vk[i, 2]
                               + B[b, r, 0] * vk[i + 1, 0] + B[b, r, 1] * vk[i + 1, 1] + B[b, r, 2] * vk[i + 1, 2])
    vm = np.zeros(HW)
    for m in range(act_flat.shape[0]):
        vm[act_flat[m]] = x[nr + m]
    om = np.zeros(HW)
    ob = np.zeros((nbat, 3))
    epba_apply(pairs, prev, wts, base, frac, g, batch, W, theta, vm, om, ob, np.zeros(0), 2)
    out = np.zeros(x.shape[0])
    if nr > 0:
        ok = np.zeros((n_knots, 3))
        for b in range(nbat):
            i = seg[b]
            for c in range(3):
                ok[i, c] += A[b, 0, c] * ob[b, 0] + A[b, 1, c] * ob[b, 1] + A[b, 2, c] * ob[b, 2]
                ok[i + 1, c] += B[b, 0, c] * ob[b, 0] + B[b, 1, c] * ob[b, 1] + B[b, 2, c] * ob[b, 2]
        for kn in range(n_knots):
            o = kvar[kn]
            if o >= 0:
                out[o] = ok[kn, 0]
                out[o + 1] = ok[kn, 1]
                out[o + 2] = ok[kn, 2]
    for m in range(act_flat.shape[0]):
        out[nr + m] = om[act_flat[m]]
    return out


@nb.njit(cache=True)
def _pair_map_row(k: int, e: int, base: np.ndarray, frac: np.ndarray, W: int, ids: np.ndarray, cf: np.ndarray,
                  cj: np.ndarray) -> int:
    """The map row of pair (k, e) with duplicate corners merged: ``ids[:n]`` (grid pixels), ``cf[:n]``."""
    nn = 0
    for side in range(2):
        ev = k if side == 0 else e
        sg = 1.0 if side == 0 else -1.0
        _corners(base[ev], W, cj)
        a = frac[ev, 0]
        bb = frac[ev, 1]
        for c in range(4):
            wc = (1 - bb) * (1 - a) if c == 0 else ((1 - bb) * a if c == 1 else (bb * (1 - a) if c == 2 else bb * a))
            t = -1
            for s in range(nn):
                if ids[s] == cj[c]:
                    t = s
            if t < 0:
                t = nn
                ids[t] = cj[c]
                cf[t] = 0.0
                nn += 1
            cf[t] += sg * wc
    return nn


@nb.njit(cache=True)
def epba_map_block(pairs: np.ndarray, prev: np.ndarray, wts: np.ndarray, base: np.ndarray, frac: np.ndarray,
                   W: int, vid: np.ndarray, n: int) -> tuple:
    """The map block ``H_MM = sum_pairs w c c^T`` in CSR form ``(data, indices, indptr)`` (sorted columns).

    ``c`` is the pair's map row with duplicate corners merged; ``vid`` = variable index of every grid pixel.
    Rows are bucketed (two passes: count, fill), then each row's duplicates are summed with a marker array
    and its columns sorted: O(entries), no global sort.
    """
    cj = np.empty(4, dtype=np.int64)
    ids = np.empty(8, dtype=np.int64)
    cf = np.empty(8)
    cnt = np.zeros(n + 1, dtype=np.int64)
    for q in range(pairs.shape[0]):
        nn = _pair_map_row(pairs[q], prev[pairs[q]], base, frac, W, ids, cf, cj)
        for x in range(nn):
            cnt[vid[ids[x]] + 1] += nn
    for i in range(n):
        cnt[i + 1] += cnt[i]
    fill = cnt[:-1].copy()
    cols = np.empty(cnt[n], dtype=np.int64)
    vals = np.empty(cnt[n])
    for q in range(pairs.shape[0]):
        nn = _pair_map_row(pairs[q], prev[pairs[q]], base, frac, W, ids, cf, cj)
        w = wts[q]
        for x in range(nn):
            r = vid[ids[x]]
            for y in range(nn):
                cols[fill[r]] = vid[ids[y]]
                vals[fill[r]] = w * cf[x] * cf[y]
                fill[r] += 1
    marker = np.full(n, -1, dtype=np.int64)
    indptr = np.zeros(n + 1, dtype=np.int64)
    out_c = np.empty(cnt[n], dtype=np.int64)
    out_v = np.empty(cnt[n])
    m = 0
    for r in range(n):
        start = m
        for t in range(cnt[r], cnt[r + 1]):
            c = cols[t]
            if marker[c] < start:
                marker[c] = m
                out_c[m] = c
                out_v[m] = vals[t]
                m += 1
            else:
                out_v[marker[c]] += vals[t]
        # insertion sort of the row's columns (rows are short)
        for a in range(start + 1, m):
            cc = out_c[a]
            vv = out_v[a]
            b = a - 1
            while b >= start and out_c[b] > cc:
                out_c[b + 1] = out_c[b]
                out_v[b + 1] = out_v[b]
                b -= 1
            out_c[b + 1] = cc
            out_v[b + 1] = vv
        indptr[r + 1] = m
    return out_v[:m].copy(), out_c[:m].astype(np.int32), indptr.astype(np.int32)
