"""numba inner loops of CMax-SLAM + SMT: warping and bilinear voting, blur, adjoint sampling, the EKF.

Every kernel is a pure function of its arguments: it allocates its output and never writes into an input.
The Python-level maths (objectives, gradients, the sliding window) live in :mod:`.frontend`,
:mod:`.backend` and :mod:`.smt`; this module only holds the loops over events and pixels.

Conventions: sensor images are ``H x W`` with pixel centres at integer coordinates (the camera model of
docs/FORMAT.md); panoramas use continuous equirectangular coordinates ``u, v`` whose pixel ``(i, j)``
covers ``[j, j+1) x [i, i+1)``, so a bilinear vote at ``(u, v)`` goes to the centres around
``(u - 0.5, v - 0.5)``; columns wrap around (longitude is periodic), rows do not.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


# ------------------------------------------------------------------------------------------ blur
def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian taps truncated at 3 sigma (radius >= 1); ``sigma <= 0`` gives ``[1.0]``."""
    if sigma <= 0:
        return np.ones(1)
    r = max(1, int(math.ceil(3.0 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


@njit(cache=True)
def blur(img: np.ndarray, k: np.ndarray, wrap_cols: bool) -> np.ndarray:
    """Separable convolution with the symmetric taps ``k``: zero padding on rows, zero or periodic on columns.

    The operator is self-adjoint (symmetric taps, zero or periodic padding), which the gradients rely on.
    """
    H, W = img.shape
    r = (k.shape[0] - 1) // 2
    nk = k.shape[0]
    pad = np.zeros(W + 2 * r)
    tmp = np.zeros((H + 2 * r, W))
    for i in range(H):
        for j in range(W):
            pad[r + j] = img[i, j]
        if wrap_cols:
            for t in range(r):
                pad[t] = img[i, (W - r + t) % W]
                pad[r + W + t] = img[i, t % W]
        row = tmp[i + r]
        for j in range(W):
            s = 0.0
            for t in range(nk):
                s += k[t] * pad[j + t]
            row[j] = s
    out = np.zeros((H, W))
    for i in range(H):
        o = out[i]
        for t in range(nk):
            kt = k[t]
            src = tmp[i + t]
            for j in range(W):
                o[j] += kt * src[j]
    return out


# ------------------------------------------------------------------------------- front-end (sensor)
@njit(cache=True)
def warp_vote_sensor(b: np.ndarray, dt: np.ndarray, omega: np.ndarray, K: np.ndarray, H: int, W: int
                     ) -> np.ndarray:
    """Image of warped events: ``p = b + dt (omega x b)`` projected by ``K``, bilinear count votes.

    Args:
        b: [N, 3] camera-frame bearings (undistorted).
        dt: [N] seconds from the packet's reference time (one value per mini-batch, repeated).
        omega: [3] angular velocity (rad/s, camera frame).
        K: 3 x 3 intrinsics of the pinhole the IWE is drawn in.
        H: IWE rows.
        W: IWE columns.
    """
    img = np.zeros((H, W))
    fx, sk, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    wx, wy, wz = omega[0], omega[1], omega[2]
    for n in range(b.shape[0]):
        bx, by, bz = b[n, 0], b[n, 1], b[n, 2]
        d = dt[n]
        px = bx + d * (wy * bz - wz * by)
        py = by + d * (wz * bx - wx * bz)
        pz = bz + d * (wx * by - wy * bx)
        if pz <= 1e-6:
            continue
        x = fx * px / pz + sk * py / pz + cx
        y = fy * py / pz + cy
        xf, yf = math.floor(x), math.floor(y)
        if xf < 0 or yf < 0 or xf >= W - 1 or yf >= H - 1:
            continue
        xx, yy = int(xf), int(yf)
        ax, ay = x - xf, y - yf
        img[yy, xx] += (1 - ax) * (1 - ay)
        img[yy, xx + 1] += ax * (1 - ay)
        img[yy + 1, xx] += (1 - ax) * ay
        img[yy + 1, xx + 1] += ax * ay
    return img


@njit(cache=True)
def grad_sensor(b: np.ndarray, dt: np.ndarray, omega: np.ndarray, K: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``sum_n d/d omega [bilinear sample of A at the warped event n]``: the adjoint of :func:`warp_vote_sensor`.

    With ``A = dF/dI`` (the objective's gradient with respect to the unblurred IWE) this is ``dF/d omega``.
    The derivative of the sample is that of the four bilinear weights, exactly the derivative of the votes.
    """
    H, W = A.shape
    fx, sk, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    wx, wy, wz = omega[0], omega[1], omega[2]
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for n in range(b.shape[0]):
        bx, by, bz = b[n, 0], b[n, 1], b[n, 2]
        d = dt[n]
        px = bx + d * (wy * bz - wz * by)
        py = by + d * (wz * bx - wx * bz)
        pz = bz + d * (wx * by - wy * bx)
        if pz <= 1e-6:
            continue
        iz = 1.0 / pz
        x = fx * px * iz + sk * py * iz + cx
        y = fy * py * iz + cy
        xf, yf = math.floor(x), math.floor(y)
        if xf < 0 or yf < 0 or xf >= W - 1 or yf >= H - 1:
            continue
        xx, yy = int(xf), int(yf)
        ax, ay = x - xf, y - yf
        a00, a01, a10, a11 = A[yy, xx], A[yy, xx + 1], A[yy + 1, xx], A[yy + 1, xx + 1]
        gx = (1 - ay) * (a01 - a00) + ay * (a11 - a10)
        gy = (1 - ax) * (a10 - a00) + ax * (a11 - a01)
        # gradient with respect to p (the rotated bearing)
        gpx = gx * fx * iz
        gpy = (gx * sk + gy * fy) * iz
        gpz = -(gx * (x - cx) + gy * (y - cy)) * iz
        # p = b + dt (omega x b): dF/domega = dt (b x g_p)
        g0 += d * (by * gpz - bz * gpy)
        g1 += d * (bz * gpx - bx * gpz)
        g2 += d * (bx * gpy - by * gpx)
    out = np.empty(3)
    out[0], out[1], out[2] = g0, g1, g2
    return out


# ------------------------------------------------------------------------------- panorama (back-end)
@njit(cache=True)
def _equirect(dx: float, dy: float, dz: float, H: int, W: int) -> tuple[float, float]:
    phi = math.atan2(dx, dz)
    rho = math.sqrt(dx * dx + dz * dz)
    theta = math.atan2(dy, rho)
    return (phi / TWO_PI + 0.5) * W, (theta / math.pi + 0.5) * H


@njit(cache=True)
def pano_vote(d: np.ndarray, batch_of: np.ndarray, phi: np.ndarray, H: int, W: int, j0: int, h0: int,
              ws: int, hs: int) -> np.ndarray:
    """Bilinear count votes of corrected world directions ``d + phi_b x d`` into a panorama crop.

    Args:
        d: [N, 3] world directions (unit) under the current trajectory.
        batch_of: [N] mini-batch index of each event.
        phi: [B, 3] small world-frame rotation correction of each mini-batch.
        H: the full panorama's rows.
        W: the full panorama's columns (u in [0, W), periodic).
        j0: the crop's first column (the crop may wrap around).
        h0: the crop's first row.
        ws: the crop's width.
        hs: the crop's height.
    """
    img = np.zeros((hs, ws))
    for n in range(d.shape[0]):
        bb = batch_of[n]
        fx, fy, fz = phi[bb, 0], phi[bb, 1], phi[bb, 2]
        x, y, z = d[n, 0], d[n, 1], d[n, 2]
        ex = x + (fy * z - fz * y)
        ey = y + (fz * x - fx * z)
        ez = z + (fx * y - fy * x)
        u, v = _equirect(ex, ey, ez, H, W)
        cu, cv = u - 0.5, v - 0.5
        uf, vf = math.floor(cu), math.floor(cv)
        jj = (int(uf) - j0) % W
        ii = int(vf) - h0
        if jj < 0 or jj >= ws - 1 or ii < 0 or ii >= hs - 1:
            continue
        au, av = cu - uf, cv - vf
        img[ii, jj] += (1 - au) * (1 - av)
        img[ii, jj + 1] += au * (1 - av)
        img[ii + 1, jj] += (1 - au) * av
        img[ii + 1, jj + 1] += au * av
    return img


@njit(cache=True)
def pano_grad(d: np.ndarray, batch_of: np.ndarray, phi: np.ndarray, H: int, W: int, j0: int, h0: int,
              A: np.ndarray) -> np.ndarray:
    """Adjoint of :func:`pano_vote`: ``dF/dphi_b`` [B, 3] given ``A = dF/dI`` on the crop."""
    hs, ws = A.shape
    g = np.zeros(phi.shape)
    su = W / TWO_PI
    sv = H / math.pi
    for n in range(d.shape[0]):
        bb = batch_of[n]
        fx, fy, fz = phi[bb, 0], phi[bb, 1], phi[bb, 2]
        x, y, z = d[n, 0], d[n, 1], d[n, 2]
        ex = x + (fy * z - fz * y)
        ey = y + (fz * x - fx * z)
        ez = z + (fx * y - fy * x)
        u, v = _equirect(ex, ey, ez, H, W)
        cu, cv = u - 0.5, v - 0.5
        uf, vf = math.floor(cu), math.floor(cv)
        jj = (int(uf) - j0) % W
        ii = int(vf) - h0
        if jj < 0 or jj >= ws - 1 or ii < 0 or ii >= hs - 1:
            continue
        au, av = cu - uf, cv - vf
        a00, a01, a10, a11 = A[ii, jj], A[ii, jj + 1], A[ii + 1, jj], A[ii + 1, jj + 1]
        gu = (1 - av) * (a01 - a00) + av * (a11 - a10)
        gv = (1 - au) * (a10 - a00) + au * (a11 - a01)
        r2 = ex * ex + ez * ez
        rho = math.sqrt(r2)
        n2 = r2 + ey * ey
        # du/de = su (z, 0, -x) / r2 ; dv/de = sv (-x y / rho, rho, -z y / rho) / n2
        cu_ = gu * su / r2
        cv_ = gv * sv / (n2 * rho)
        gex = cu_ * ez - cv_ * ex * ey
        gey = cv_ * r2
        gez = -cu_ * ex - cv_ * ez * ey
        # e = d + phi x d: dF/dphi = d x g_e
        g[bb, 0] += y * gez - z * gey
        g[bb, 1] += z * gex - x * gez
        g[bb, 2] += x * gey - y * gex
    return g


@njit(cache=True)
def mark_footprint(b: np.ndarray, R: np.ndarray, H: int, W: int, radius: int) -> np.ndarray:
    """Pixels of a panorama (uint8 0/1) within ``radius`` of where the bearings ``b`` [N, 3] land under R."""
    m = np.zeros((H, W), dtype=np.uint8)
    for n in range(b.shape[0]):
        x = R[0, 0] * b[n, 0] + R[0, 1] * b[n, 1] + R[0, 2] * b[n, 2]
        y = R[1, 0] * b[n, 0] + R[1, 1] * b[n, 1] + R[1, 2] * b[n, 2]
        z = R[2, 0] * b[n, 0] + R[2, 1] * b[n, 1] + R[2, 2] * b[n, 2]
        u, v = _equirect(x, y, z, H, W)
        jc, ic = int(math.floor(u)), int(math.floor(v))
        for di in range(-radius, radius + 1):
            ii = ic + di
            if ii < 0 or ii >= H:
                continue
            for dj in range(-radius, radius + 1):
                m[ii, (jc + dj) % W] = 1
    return m


@njit(cache=True)
def pano_vote_full(d: np.ndarray, H: int, W: int) -> np.ndarray:
    """Bilinear count votes of world directions ``d`` [N, 3] into a full ``H x W`` panorama (periodic u)."""
    img = np.zeros((H, W))
    for n in range(d.shape[0]):
        u, v = _equirect(d[n, 0], d[n, 1], d[n, 2], H, W)
        cu, cv = u - 0.5, v - 0.5
        uf, vf = math.floor(cu), math.floor(cv)
        ii = int(vf)
        au, av = cu - uf, cv - vf
        j_a = int(uf) % W
        j_b = (j_a + 1) % W
        if ii >= 0 and ii < H:
            img[ii, j_a] += (1 - au) * (1 - av)
            img[ii, j_b] += au * (1 - av)
        if ii + 1 >= 0 and ii + 1 < H:
            img[ii + 1, j_a] += (1 - au) * av
            img[ii + 1, j_b] += au * av
    return img


# ------------------------------------------------------------------------------------------- SMT EKF
@njit(cache=True)
def ekf_gradient_map(pix: np.ndarray, t_s: np.ndarray, pol: np.ndarray, u: np.ndarray, v: np.ndarray,
                     pu: np.ndarray, pv: np.ndarray, n_pix: int, H: int, W: int, C: float, p0: float,
                     rel_noise: float, abs_noise: float, tau_min: float, tau_max: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel EKF on the panorama's log-intensity gradient (SMT's mapping step).

    Each event at sensor pixel ``pix[n]`` with ``tau = t - t_prev`` since that pixel's previous event is a
    measurement ``z = pol C / tau`` of ``h(g) = g . pdot`` (the brightness change rate along the
    pixel's path, ``pdot = (pu, pv)`` in panorama pixels per second), at the panorama pixel under
    ``(u, v)``. ``z`` is SMT's ``1 / tau`` measurement scaled by C (``h = g . v / C`` there). Measurement
    noise ``(rel_noise |z|)^2 + abs_noise^2``; ``tau`` is clipped to ``[tau_min, tau_max]``.

    Returns:
        (g [H, W, 2], P [H, W, 3] as (P_uu, P_uv, P_vv), hits [H, W] int32, used: number of updates as [1]).
    """
    g = np.zeros((H, W, 2))
    P = np.zeros((H, W, 3))
    for i in range(H):
        for j in range(W):
            P[i, j, 0] = p0
            P[i, j, 2] = p0
    hits = np.zeros((H, W), dtype=np.int32)
    last = np.full(n_pix, -1.0)
    used = np.zeros(1, dtype=np.int64)
    for n in range(pix.shape[0]):
        k = pix[n]
        tp = last[k]
        last[k] = t_s[n]
        if tp < 0:
            continue
        tau = t_s[n] - tp
        if tau < tau_min:
            tau = tau_min
        if tau > tau_max:
            tau = tau_max
        i = int(math.floor(v[n]))
        j = int(math.floor(u[n])) % W
        if i < 0 or i >= H:
            continue
        z = pol[n] * C / tau
        hu, hv = pu[n], pv[n]
        puu, puv, pvv = P[i, j, 0], P[i, j, 1], P[i, j, 2]
        # S = h P h^T + R ; K = P h^T / S
        phu = puu * hu + puv * hv
        phv = puv * hu + pvv * hv
        R = (rel_noise * z) ** 2 + abs_noise * abs_noise
        S = hu * phu + hv * phv + R
        if S <= 0:
            continue
        ku, kv = phu / S, phv / S
        r = z - (g[i, j, 0] * hu + g[i, j, 1] * hv)
        g[i, j, 0] += ku * r
        g[i, j, 1] += kv * r
        # P = P - K h P (symmetric form)
        P[i, j, 0] = puu - ku * phu
        P[i, j, 1] = puv - ku * phv
        P[i, j, 2] = pvv - kv * phv
        hits[i, j] += 1
        used[0] += 1
    return g, P, hits, used
