"""Motion geometry: the per-pixel motion tensor of a scene's trajectory on the panorama."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from benchmark.metrics.reference_free.config import ContextConfig


def _lut(camera: Any, pad_px: float = 24.0) -> tuple[np.ndarray, float, float, float]:
    """Border-distance lookup table over normalised pinhole coordinates (cells of 1 sensor px).

    Returns ``(lut (ny, nx, 2) float32, x0, y0, cells per unit)``: for each cell centre (x/z, y/z), the
    distance in sensor px of its (distorted) projection to the nearest vertical and horizontal sensor edge,
    negative outside; -1e3 where the lens model is not invertible.
    """
    w, h = int(camera.width), int(camera.height)
    n = 16
    xs = np.concatenate([np.linspace(-0.5, w - 0.5, 4 * n), np.full(4 * n, w - 0.5),
                         np.linspace(w - 0.5, -0.5, 4 * n), np.full(4 * n, -0.5)])
    ys = np.concatenate([np.full(4 * n, -0.5), np.linspace(-0.5, h - 0.5, 4 * n),
                         np.full(4 * n, h - 0.5), np.linspace(h - 0.5, -0.5, 4 * n)])
    b = np.asarray(camera.unproject(np.stack([xs, ys], axis=-1)), dtype=np.float64)
    z = np.maximum(b[:, 2], 0.1)  # fisheyes beyond ~84 deg off-axis are cut there
    xn, yn = b[:, 0] / z, b[:, 1] / z
    f = max(float(camera.fx), float(camera.fy))
    lim = 10.0
    x0, x1 = max(xn.min(), -lim), min(xn.max(), lim)
    y0, y1 = max(yn.min(), -lim), min(yn.max(), lim)
    pad = pad_px / f  # > half of the largest per-step sensor motion, so entry ramps start outside
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    linv = f
    nx = int(math.ceil((x1 - x0) * linv))
    ny = int(math.ceil((y1 - y0) * linv))
    gx = x0 + (np.arange(nx) + 0.5) / linv
    gy = y0 + (np.arange(ny) + 0.5) / linv
    d = np.stack(np.broadcast_arrays(gx[None, :], gy[:, None], 1.0), axis=-1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    px, valid = camera.project(d)
    px = np.asarray(px, dtype=np.float64)
    lut = np.empty((ny, nx, 2), np.float32)
    lut[..., 0] = np.minimum(px[..., 0] + 0.5, w - 0.5 - px[..., 0])
    lut[..., 1] = np.minimum(px[..., 1] + 0.5, h - 0.5 - px[..., 1])
    # outside the lens model's invertible range (or behind): far outside
    inside_rect = (lut[..., 0] >= 0) & (lut[..., 1] >= 0)
    lut[~np.asarray(valid, dtype=bool) & inside_rect] = -1e3
    lut[~np.isfinite(lut)] = -1e3
    return np.ascontiguousarray(lut), float(x0), float(y0), float(linv)


def _border_bearings(camera: Any, spacing: float) -> np.ndarray:
    w, h = int(camera.width), int(camera.height)
    nx = max(2, int(math.ceil(w / spacing)) + 1)
    ny = max(2, int(math.ceil(h / spacing)) + 1)
    xs = np.linspace(-0.5, w - 0.5, nx)
    ys = np.linspace(-0.5, h - 0.5, ny)
    px = np.concatenate([np.stack([xs, np.full(nx, -0.5)], -1), np.stack([xs, np.full(nx, h - 0.5)], -1),
                         np.stack([np.full(ny, -0.5), ys], -1), np.stack([np.full(ny, w - 0.5), ys], -1)])
    return np.asarray(camera.unproject(px), dtype=np.float64)


def _greedy_bounds(dist: np.ndarray, cap_px: float, cap_n: int) -> np.ndarray:
    """Indices (into the fine grid) where steps start.

    Each step moves at most ``cap_px`` (unless one fine interval alone does) and spans at most ``cap_n``
    fine intervals.
    """
    out = []
    acc = 0.0
    n = 0
    for i, d in enumerate(dist.tolist()):
        if n and (acc + d > cap_px or n >= cap_n):
            out.append(i)
            acc = 0.0
            n = 0
        acc += d
        n += 1
    return np.asarray(out, dtype=np.int64)


def _step_edges(camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, t0: float, t1: float, W: int,
                config: ContextConfig) -> np.ndarray:
    """Time-step edges (us, sorted, ending at ``t1``) so the fastest footprint pixel moves <= ``max_step_px``.

    A fine grid (<= 1 ms and <= a quarter of the step cap) bounds the footprint's speed; a new step starts
    when the accumulated motion or duration would exceed its cap, and a fine interval that alone moves more
    than ``max_step_px`` is split evenly.
    """
    from panoscan.geometry import (
        interpolate_quats,
        quat_conjugate,
        quat_multiply,
        quat_to_matrix,
        quat_to_rotvec,
    )

    kpx = W / (2 * math.pi)
    fine_dt = min(1000.0, config.max_step_s * 1e6 / 4)
    nf = int(math.ceil((t1 - t0) / fine_dt)) + 1
    tf = np.linspace(t0, t1, nf)
    qf = interpolate_quats(traj_t_us, traj_q, tf)
    rel = quat_multiply(qf[1:], quat_conjugate(qf[:-1]))
    ang = np.linalg.norm(quat_to_rotvec(rel), axis=-1)  # rad per fine interval
    coarse = _border_bearings(camera, max(camera.width, camera.height) / 16)
    Rf = quat_to_matrix(qf[:-1])
    lat_y = np.abs(coarse @ Rf[:, 1, :].T).max(axis=0)  # |d_y| of the border samples
    cos_lat = np.maximum(np.sqrt(np.clip(1 - lat_y ** 2, 0, 1)), config.min_cos_lat)
    dist = kpx * ang / cos_lat  # px moved by the fastest footprint pixel per fine interval
    max_fine = max(1, int(config.max_step_s * 1e6 / fine_dt))
    bounds = _greedy_bounds(dist, config.max_step_px, max_fine)
    idx = np.unique(np.concatenate([[0], bounds, [nf - 1]]))
    edges = [tf[idx[:-1]]]
    big = np.flatnonzero(dist > config.max_step_px)
    if big.size:
        extra = []
        for i in big:
            k = int(math.ceil(dist[i] / config.max_step_px))
            extra.append(tf[i] + (tf[i + 1] - tf[i]) * np.arange(1, k) / k)
        edges.append(np.concatenate(extra))
    return np.unique(np.concatenate(edges + [[t1]]))


def _moving_steps(traj_t_us: np.ndarray, traj_q: np.ndarray, te: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The steps between the edges ``te`` that rotate at all (a still step adds nothing to the tensor).

    Returns:
        (R at each step's mid time (n, 3, 3), mean world angular velocity (n, 3) rad/s, durations (n,) s).
    """
    from panoscan.geometry import (
        interpolate_quats,
        quat_conjugate,
        quat_multiply,
        quat_to_matrix,
        quat_to_rotvec,
    )

    ta, tb = te[:-1], te[1:]
    tm = 0.5 * (ta + tb)
    qa = interpolate_quats(traj_t_us, traj_q, ta)
    qb = interpolate_quats(traj_t_us, traj_q, tb)
    omega = quat_to_rotvec(quat_multiply(qb, quat_conjugate(qa))) / ((tb - ta)[:, None] * 1e-6)
    moving = np.linalg.norm(omega, axis=-1) > 0
    tm, ta, tb, omega = tm[moving], ta[moving], tb[moving], omega[moving]
    if tm.shape[0] == 0:
        return np.zeros((0, 3, 3)), omega, np.zeros(0)
    R = np.ascontiguousarray(quat_to_matrix(interpolate_quats(traj_t_us, traj_q, tm)))
    return R, omega, (tb - ta) * 1e-6


def _footprint_boxes(camera: Any, R: np.ndarray, border: np.ndarray, H: int, W: int, margin: int = 2
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per step, the panorama box its footprint lies in: (row start, row end, column start, column count).

    The box bounds the sensor border's projection (``margin`` px around it; columns may wrap); when a pole
    is inside the footprint the box spans the whole width and reaches that pole. Steps are done 2048 at a
    time to bound memory.
    """
    n = R.shape[0]
    v0, v1 = np.zeros(n, np.int64), np.zeros(n, np.int64)
    u0, ul = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for s in range(0, n, 2048):
        Rs = R[s:s + 2048]
        d = np.matmul(border[None], np.swapaxes(Rs, 1, 2))  # (n, b, 3) world directions
        u = (np.arctan2(d[..., 0], d[..., 2]) / (2 * math.pi) + 0.5) * W
        v = (np.arcsin(np.clip(d[..., 1], -1, 1)) / math.pi + 0.5) * H
        vlo = np.floor(v.min(axis=1)).astype(np.int64) - margin
        vhi = np.ceil(v.max(axis=1)).astype(np.int64) + margin + 1
        us = np.sort(u, axis=1)
        gaps = np.concatenate([np.diff(us, axis=1), (us[:, :1] + W - us[:, -1:])], axis=1)
        g = np.argmax(gaps, axis=1)
        rows = np.arange(len(Rs))
        start = us[rows, (g + 1) % us.shape[1]]
        width = W - gaps[rows, g]
        ustart = np.floor(start).astype(np.int64) - margin
        ulen = np.ceil(width).astype(np.int64) + 2 * margin + 2
        for sign in (-1.0, 1.0):  # poles inside the footprint: full width, box extended to the pole
            dc = Rs[:, 1, :] * sign  # R^T (0, sign, 0)
            _, ok = camera.project(dc)
            ok = np.asarray(ok, dtype=bool)
            ustart[ok] = 0
            ulen[ok] = W
            if sign < 0:
                vlo[ok] = 0
            else:
                vhi[ok] = H
        v0[s:s + 2048] = np.clip(vlo, 0, H)
        v1[s:s + 2048] = np.clip(vhi, 0, H)
        u0[s:s + 2048] = np.mod(ustart, W)
        ul[s:s + 2048] = np.minimum(ulen, W)
    return v0, v1, u0, ul


def _edge_ramp(camera: Any, border: np.ndarray, omega: np.ndarray, dt: np.ndarray) -> float:
    """Width (sensor px) of the border ramp: 1 + half the largest sensor-plane motion of one step.

    Pinhole bound: ``|d px / dt| <= f |omega| (1 + r^2)`` with r the largest normalised border radius.
    """
    r2 = float(np.max((border[:, 0] ** 2 + border[:, 1] ** 2) / np.maximum(border[:, 2], 0.1) ** 2))
    f = max(float(camera.fx), float(camera.fy))
    max_move = f * (1.0 + r2) * float(np.max(np.linalg.norm(omega, axis=-1) * dt))
    return 1.0 + 0.5 * max_move


def _symmetric_tensor(Muu: np.ndarray, Muv: np.ndarray, Mvv: np.ndarray) -> np.ndarray:
    """The H x W x 2 x 2 tensor of the three accumulated components."""
    M = np.empty(Muu.shape + (2, 2))
    M[..., 0, 0] = Muu
    M[..., 0, 1] = Muv
    M[..., 1, 0] = Muv
    M[..., 1, 1] = Mvv
    return M


def motion_tensor(camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int,
                  t_range_us: tuple[int, int], *, config: ContextConfig | None = None
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Motion tensor M (H x W x 2 x 2), coverage S (H x W) and the number of time steps used.

    Time steps are placed so that the fastest footprint pixel moves at most ``max_step_px`` (latitudes
    beyond ``acos(min_cos_lat)`` excepted) and no step is longer than ``max_step_s``; each step uses the
    rotation at its mid time and the mean world-frame angular velocity over it, and visits only the
    bounding box of the footprint (from the sensor border's projection, 2 px margin; the whole width when
    a pole is inside).
    """
    from benchmark.metrics.reference_free import _kernels as K

    config = config or ContextConfig()
    t0, t1 = float(t_range_us[0]), float(t_range_us[1])
    Muu, Muv, Mvv, S = (np.zeros((H, W)) for _ in range(4))
    if not t1 > t0:
        return np.zeros((H, W, 2, 2)), S, 0
    # 1. step boundaries from the footprint's speed; 2. the steps that move
    te = _step_edges(camera, traj_t_us, traj_q, t0, t1, W, config)
    R, omega, dt = _moving_steps(traj_t_us, traj_q, te)
    n = R.shape[0]
    if n == 0:
        return np.zeros((H, W, 2, 2)), S, 0
    # 3. footprint boxes from the border (a sample every 2 sensor px; the 2-px box margin covers the rest)
    border = _border_bearings(camera, 2.0)
    v0, v1, u0, ul = _footprint_boxes(camera, R, border, H, W)
    edge = _edge_ramp(camera, border, omega, dt)
    lut, lx0, ly0, linv = _lut(camera, pad_px=max(24.0, edge + 2.0))
    theta = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 2 * math.pi
    K.accumulate_motion(R, np.ascontiguousarray(omega), dt, v0, v1, u0, ul, np.sin(theta), np.cos(theta),
                        np.sin(phi), np.cos(phi), lut, lx0, ly0, linv, float(camera.fx), float(camera.fy),
                        edge, Muu, Muv, Mvv, S)
    return _symmetric_tensor(Muu, Muv, Mvv), S, int(n)
