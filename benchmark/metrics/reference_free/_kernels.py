"""Numba kernels of the reference-free metrics' event side (imported lazily: numba is slow to import).

Both kernels are single-threaded loops that accumulate into caller-allocated arrays, so a caller can stream
events or time steps in chunks. The maths is documented in :mod:`benchmark.metrics.reference_free`.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, nogil=True)
def accumulate_motion(R, omega, dt, v0, v1, u0, ulen, sin_t, cos_t, sin_p, cos_p, lut, lx0, ly0, linv,
                      fx, fy, edge, Muu, Muv, Mvv, S):  # pragma: no cover - compiled
    """Add rho dt v v^T / |v| to M and rho |v| dt to S over each step's footprint box.

    A pixel near the sensor border counts with the fraction of the step it spends inside (its distance to
    the border over its sensor-plane motion during the step, per axis), so that the sum over steps
    integrates the footprint's entry and exit to second order instead of in whole steps.

    Args:
        R: (n, 3, 3) camera-to-world rotation at each step's mid time.
        omega: (n, 3) world-frame angular velocity (rad/s) over each step.
        dt: (n,) step lengths in seconds.
        v0: (n,) first panorama row of each step's box.
        v1: (n,) one past its last row.
        u0: (n,) its first column (columns wrap).
        ulen: (n,) its number of columns.
        sin_t: (H,) sine of each row's latitude.
        cos_t: (H,) cosine of each row's latitude.
        sin_p: (W,) sine of each column's longitude.
        cos_p: (W,) cosine of each column's longitude.
        lut: (ny, nx, 2) float32: for each normalised pinhole coordinate (x/z, y/z), the distance (sensor
            px) of its projection to the nearest left/right and top/bottom sensor edge (negative outside).
        lx0: normalised x of the lut's first column edge.
        ly0: normalised y of the lut's first row edge.
        linv: lut cells per normalised unit.
        fx: the camera's fx.
        fy: its fy.
        edge: distance to the border (sensor px) beyond which a pixel is inside for the whole step (more
            than half the largest per-step sensor motion plus a lut cell).
        Muu: (H, W) float64 accumulator of M[0, 0].
        Muv: (H, W) float64 accumulator of M[0, 1].
        Mvv: (H, W) float64 accumulator of M[1, 1].
        S: (H, W) float64 accumulator of the coverage.
    """
    H = Muu.shape[0]
    W = Muu.shape[1]
    ny = lut.shape[0]
    nx = lut.shape[1]
    kW = W / (2.0 * math.pi)
    kH = H / math.pi
    area = (2.0 * math.pi / W) * (math.pi / H)
    for k in range(R.shape[0]):
        r00 = R[k, 0, 0]
        r01 = R[k, 0, 1]
        r02 = R[k, 0, 2]
        r10 = R[k, 1, 0]
        r11 = R[k, 1, 1]
        r12 = R[k, 1, 2]
        r20 = R[k, 2, 0]
        r21 = R[k, 2, 1]
        r22 = R[k, 2, 2]
        ox = omega[k, 0]
        oy = omega[k, 1]
        oz = omega[k, 2]
        h = dt[k]
        for i in range(v0[k], v1[k]):
            ct = cos_t[i]
            st = sin_t[i]
            for jj in range(ulen[k]):
                j = u0[k] + jj
                if j >= W:
                    j -= W
                elif j < 0:
                    j += W
                dx = ct * sin_p[j]
                dy = st
                dz = ct * cos_p[j]
                zc = r02 * dx + r12 * dy + r22 * dz
                if zc <= 1e-9:
                    continue
                xn = (r00 * dx + r10 * dy + r20 * dz) / zc
                yn = (r01 * dx + r11 * dy + r21 * dz) / zc
                gx = (xn - lx0) * linv - 0.5
                gy = (yn - ly0) * linv - 0.5
                if gx < 0.0 or gy < 0.0 or gx >= nx - 1 or gy >= ny - 1:
                    continue
                ix = int(gx)
                iy = int(gy)
                ex = lut[iy, ix, 0]
                ey = lut[iy, ix, 1]
                if ex <= -8.0 or ey <= -8.0:
                    continue
                rx = oy * dz - oz * dy
                ry = oz * dx - ox * dz
                rz = ox * dy - oy * dx
                frac = 1.0
                if ex < edge or ey < edge:
                    # near the border: bilinear distance and the fraction of the step spent inside
                    ax = gx - ix
                    ay = gy - iy
                    ex = ((1.0 - ax) * (1.0 - ay) * ex + ax * (1.0 - ay) * lut[iy, ix + 1, 0]
                          + (1.0 - ax) * ay * lut[iy + 1, ix, 0] + ax * ay * lut[iy + 1, ix + 1, 0])
                    ey = ((1.0 - ax) * (1.0 - ay) * ey + ax * (1.0 - ay) * lut[iy, ix + 1, 1]
                          + (1.0 - ax) * ay * lut[iy + 1, ix, 1] + ax * ay * lut[iy + 1, ix + 1, 1])
                    # camera-frame motion -R^T r_dot -> sensor-plane motion over the step (pinhole approx.)
                    cx_ = -(r00 * rx + r10 * ry + r20 * rz)
                    cy_ = -(r01 * rx + r11 * ry + r21 * rz)
                    cz_ = -(r02 * rx + r12 * ry + r22 * rz)
                    sx = abs(fx * (cx_ - xn * cz_) / zc) * h
                    sy = abs(fy * (cy_ - yn * cz_) / zc) * h
                    if ex >= 0.5 * sx:
                        wx = 1.0
                    elif sx > 0.0:
                        wx = ex / sx + 0.5
                    else:
                        wx = 0.0
                    if ey >= 0.5 * sy:
                        wy = 1.0
                    elif sy > 0.0:
                        wy = ey / sy + 0.5
                    else:
                        wy = 0.0
                    if wx <= 0.0 or wy <= 0.0:
                        continue
                    frac = wx * wy
                ud = kW * (dz * rx - dx * rz) / (ct * ct)
                vd = kH * ry / ct
                sp = math.sqrt(ud * ud + vd * vd)
                if sp <= 0.0:
                    continue
                rho = fx * fy / (zc * zc * zc) * area * ct * frac
                a = rho * h / sp
                Muu[i, j] += a * ud * ud
                Muv[i, j] += a * ud * vd
                Mvv[i, j] += a * vd * vd
                S[i, j] += rho * sp * h


@njit(cache=True, nogil=True)
def accumulate_events(u_all, v_all, x, y, t, p, E, last_t, last_u, last_v, open_pair, pair_every, cand, pu0,
                      pv0, pu1, pv1, po, npairs):  # pragma: no cover - compiled
    """Bilinear unsigned votes of events at panorama coordinates; optionally collect consecutive event pairs.

    Args:
        u_all: (n,) continuous equirectangular u of the events (docs/FORMAT.md).
        v_all: (n,) their v.
        x: (n,) sensor columns.
        y: (n,) sensor rows.
        t: (n,) int64 times (us).
        p: (n,) int32 polarities.
        E: (H, W) float64 accumulator. A vote of 1 goes bilinearly to (u - 0.5, v - 0.5), wrapping in u,
            dropping taps outside the rows (``panoscan.geometry.event_map``'s convention).
        last_t: (h, w) int64 time of each sensor pixel's last event group (-1 before its first event).
        last_u: (h, w) u of that group.
        last_v: (h, w) v of that group.
        open_pair: (h, w) index of the pair that ends at that group (-1: none kept).
        pair_every: keep every ``pair_every``-th candidate pair (0 disables pair collection).
        cand: (1,) int64 running count of candidate pairs.
        pu0: pair start u (float32 output).
        pv0: pair start v.
        pu1: pair end u.
        pv1: pair end v.
        po: summed polarity of the pair's end group (int32).
        npairs: (1,) int64 number of pairs written.
    """
    H = E.shape[0]
    W = E.shape[1]
    cap = pu0.shape[0]
    for n in range(x.shape[0]):
        u = u_all[n]
        v = v_all[n]
        uu = u - 0.5
        vv = v - 0.5
        j0 = math.floor(uu)
        i0 = math.floor(vv)
        fu = uu - j0
        fv = vv - i0
        ja = int(j0) % W
        jb = ja + 1
        if jb == W:
            jb = 0
        ia = int(i0)
        ib = ia + 1
        if ia >= 0 and ia < H:
            E[ia, ja] += (1.0 - fu) * (1.0 - fv)
            E[ia, jb] += fu * (1.0 - fv)
        if ib >= 0 and ib < H:
            E[ib, ja] += (1.0 - fu) * fv
            E[ib, jb] += fu * fv
        if pair_every > 0:
            xi = x[n]
            yi = y[n]
            tn = t[n]
            if last_t[yi, xi] == tn:
                k = open_pair[yi, xi]
                if k >= 0:
                    po[k] += p[n]
            else:
                if last_t[yi, xi] >= 0:
                    cand[0] += 1
                    if cand[0] % pair_every == 0 and npairs[0] < cap:
                        k = npairs[0]
                        pu0[k] = last_u[yi, xi]
                        pv0[k] = last_v[yi, xi]
                        pu1[k] = u
                        pv1[k] = v
                        po[k] = p[n]
                        open_pair[yi, xi] = k
                        npairs[0] = k + 1
                    else:
                        open_pair[yi, xi] = -1
                last_t[yi, xi] = tn
                last_u[yi, xi] = u
                last_v[yi, xi] = v
