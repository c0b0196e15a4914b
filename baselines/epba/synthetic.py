"""Synthetic EPBA / EMBA problems with known rotations and map (for tests and the perf script).

A smooth random log-brightness map on a small panorama, a yaw sweep with a pitch/roll wobble as the
linear-spline ground truth, random event times at random sensor pixels, and *real-valued* "polarities"
``s_k = (M(p_k) - M(p_prev)) / C`` computed from the true map and rotations, so the EPBA residuals are
exactly zero at the truth (a noise-free problem). ``sign=True`` rounds them to +-1 instead (a realistic
but no longer exact problem).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from baselines.epba.events import EventSet, pair_previous
from baselines.epba.solve import Problem, make_problem, project_events
from baselines.epba.spline import knot_times, retract
from panoscan.geometry import Camera, so3_exp

__all__ = ["Synthetic", "make_synthetic", "smooth_map", "bilinear"]


@dataclass(frozen=True)
class Synthetic:
    """A synthetic problem: the problem, the true rotations and map, and the camera."""

    problem: Problem
    R_true: np.ndarray
    M_true: np.ndarray
    camera: Camera


def smooth_map(H: int, W: int, rng: np.random.Generator, n_waves: int = 12, amp: float = 1.0) -> np.ndarray:
    """A smooth log map, periodic in longitude: a sum of random low-frequency waves."""
    v = (np.arange(H)[:, None] + 0.5) / H * math.pi
    u = (np.arange(W)[None, :] + 0.5) / W * 2 * math.pi
    M = np.zeros((H, W))
    for _ in range(n_waves):
        ku = rng.integers(1, 8)
        kv = rng.uniform(0.5, 6.0)
        M += rng.uniform(0.3, 1.0) * np.sin(ku * u + kv * v + rng.uniform(0, 2 * math.pi))
    return amp * M / np.abs(M).max()


def bilinear(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear values of M at pixel-index coordinates (columns wrap; rows clamped)."""
    H, W = M.shape
    j0 = np.floor(uv[:, 0])
    i0 = np.clip(np.floor(uv[:, 1]), 0, H - 2)
    a = uv[:, 0] - j0
    b = uv[:, 1] - i0
    j0 = j0.astype(np.int64) % W
    j1 = (j0 + 1) % W
    i0 = i0.astype(np.int64)
    return ((1 - b) * ((1 - a) * M[i0, j0] + a * M[i0, j1]) + b * ((1 - a) * M[i0 + 1, j0] + a * M[i0 + 1, j1]))


def make_synthetic(*, H: int = 32, W: int = 64, sensor: tuple[int, int] = (24, 32), hfov_deg: float = 50.0,
                   duration_s: float = 1.0, speed_dps: float = 60.0, dt_knot: float = 0.1, n_events: int = 20000,
                   batch: int = 100, C: float = 0.2, sign: bool = False, seed: int = 0, gate: float = 10.0
                   ) -> Synthetic:
    """Build a synthetic problem (see the module docstring)."""
    rng = np.random.default_rng(seed)
    h, w = sensor
    cam = Camera.pinhole(w, h, hfov_deg)
    M = smooth_map(H, W, rng)
    knots = knot_times(0, int(duration_s * 1e6), dt_knot)
    tk = (knots - knots[0]) * 1e-6
    yaw = np.radians(speed_dps) * tk
    wob = np.radians(3.0) * np.sin(2 * math.pi * tk / 0.7)
    rv = np.stack([0.5 * wob, yaw, 0.3 * wob], axis=-1)
    R = so3_exp(rv)
    R = np.einsum("ji,kjl->kil", R[0], R)  # first knot = identity
    t = np.sort(rng.integers(0, int(duration_s * 1e6), n_events)).astype(np.int64)
    pix = rng.integers(0, h * w, n_events).astype(np.int32)
    prev = pair_previous(pix, h * w)
    ev0 = EventSet(pix=pix, t=t, s=np.ones(n_events), prev=prev, batch=batch, n_total=n_events,
                   n_pixels=h * w, fraction_pixels=1.0)
    pb0 = make_problem(ev0, cam.bearings(), knots, (H, W), C, gate)
    uv = project_events(pb0, R)[0]
    val = bilinear(M, uv)
    s = np.where(prev >= 0, (val - val[np.maximum(prev, 0)]) / C, 1.0)
    if sign:
        s = np.where(s >= 0, 1.0, -1.0)
    ev = EventSet(pix=pix, t=t, s=s, prev=prev, batch=batch, n_total=n_events, n_pixels=h * w,
                  fraction_pixels=1.0)
    return Synthetic(problem=make_problem(ev, cam.bearings(), knots, (H, W), C, gate), R_true=R, M_true=M,
                     camera=cam)


def perturb(R: np.ndarray, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Control rotations perturbed by random left rotations of ``sigma_deg`` per axis (knot 0 kept)."""
    d = np.radians(sigma_deg) * rng.standard_normal((R.shape[0], 3))
    d[0] = 0.0
    return retract(R, d)
