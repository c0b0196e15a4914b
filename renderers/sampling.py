"""Planned render times for a rotating camera (ESIM-style adaptive sampling, decided before rendering).

For a purely rotating camera the image motion does not depend on scene depth: a world direction seen at
camera-frame bearing b moves with angular velocity omega (any frame: only |omega| matters here) as
db/dt = -omega_c x b, so its pixel moves at |M(b) omega_c| <= sigma_max(M(b)) |omega|, where
M(b) = d pixel / d (small rotation) is the 2 x 3 Jacobian of the lens projection (distortion included).
With G = max over the sensor of sigma_max(M) (:func:`max_flow_gain`), no pixel moves more than
G * (rotation angle travelled) between two times. :func:`plan_render_times` places frames so that this
bound stays <= ``max_px`` between consecutive frames, and at least ``min_rate_hz`` frames per second.

The bound is conservative in three ways (so the planned rate is somewhat higher than strictly needed):
the worst pixel and the worst rotation axis are assumed at once; the rotation speed of a trajectory
segment is the largest of |omega| at its two samples and its slerp speed (angle / dt); and G, evaluated
on a grid over the sensor (its edges included), is raised by 2 %.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["max_flow_gain", "plan_render_times", "expected_frame_count", "DEFAULT_MIN_RATE_HZ",
           "DEFAULT_MAX_RATE_HZ"]

#: Lowest frame rate even when the camera barely moves: a 10 ms grid keeps the simulator's low-pass and
#: noise processes (v2e cutoffs of tens to hundreds of Hz) sampled finely enough.
DEFAULT_MIN_RATE_HZ = 100.0
#: Highest frame rate (10 us): far above any scan speed the presets draw (1000 deg/s on a 1280 px sensor
#: needs about 40 kHz at 0.5 px); above it ``max_px`` is no longer guaranteed (a warning says so).
DEFAULT_MAX_RATE_HZ = 100_000.0
_GAIN_MARGIN = 1.02
_GRID = 129


def max_flow_gain(camera: Any, *, grid: int = _GRID) -> float:
    """Largest pixel speed per unit angular speed over the sensor (pixels per radian), distortion included.

    Evaluated on a ``grid`` x ``grid`` lattice of points spanning the sensor edge to edge (or every pixel
    edge and centre of a smaller sensor) by central differences of ``camera.project``; then raised by 2 %.
    """
    from panoscan.geometry import so3_exp

    w, h = camera.width, camera.height
    xs = np.linspace(-0.5, w - 0.5, min(grid, 2 * w + 1))
    ys = np.linspace(-0.5, h - 0.5, min(grid, 2 * h + 1))
    pts = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    b = camera.unproject(pts)
    eps = 1e-5
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        Rp, Rm = so3_exp(e), so3_exp(-e)
        p_plus, _ = camera.project(b @ Rp.T)
        p_minus, _ = camera.project(b @ Rm.T)
        cols.append((p_plus - p_minus) / (2 * eps))
    M = np.stack(cols, axis=-1)  # [n, 2, 3]
    A = M @ np.swapaxes(M, -1, -2)  # [n, 2, 2]; sigma_max^2 = largest eigenvalue
    tr = A[:, 0, 0] + A[:, 1, 1]
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    lam = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    gain = float(np.sqrt(np.nanmax(lam)))
    if not (math.isfinite(gain) and gain > 0):
        raise PanoScanError(f"cannot bound the image motion of this camera (gain {gain})")
    return gain * _GAIN_MARGIN


def _segment_speed(trajectory: Any) -> tuple[np.ndarray, np.ndarray]:
    """(t seconds [N], rotation speed rad/s of each of the N - 1 segments)."""
    t_us = np.asarray(trajectory.t_us, dtype=np.int64)
    q = np.asarray(trajectory.q, dtype=np.float64)
    if t_us.ndim != 1 or len(t_us) < 2 or q.shape != (len(t_us), 4):
        raise PanoScanError(f"trajectory needs t_us [N >= 2] and q [N, 4], got {t_us.shape} and {q.shape}")
    dt = np.diff(t_us).astype(np.float64) * 1e-6
    if np.any(dt <= 0):
        raise PanoScanError("trajectory times must be strictly increasing")
    q0, q1 = q[:-1], q[1:]
    s = np.where(np.sum(q0 * q1, axis=1) < 0, -1.0, 1.0)[:, None]
    angle = 4.0 * np.arctan2(np.linalg.norm(q0 - s * q1, axis=1), np.linalg.norm(q0 + s * q1, axis=1))
    speed = angle / dt
    omega = getattr(trajectory, "omega", None)
    if omega is not None:
        om = np.linalg.norm(np.asarray(omega, dtype=np.float64), axis=1)
        if om.shape == (len(t_us),):
            speed = np.maximum(speed, np.maximum(om[:-1], om[1:]))
    return t_us, speed


def plan_render_times(trajectory: Any, camera: Any, *, max_px: float = 0.5,
                      min_rate_hz: float = DEFAULT_MIN_RATE_HZ,
                      max_rate_hz: float = DEFAULT_MAX_RATE_HZ) -> np.ndarray:
    """Render times (int64 us) such that no pixel moves more than ``max_px`` between consecutive frames.

    Args:
        trajectory: a :class:`panoscan.trajectories.Trajectory` (uses ``t_us``, ``q`` and ``omega``).
        camera: the :class:`panoscan.geometry.Camera`.
        max_px: largest image motion between two frames (ESIM's lambda), in pixels.
        min_rate_hz: at least this many frames per second.
        max_rate_hz: at most this many (then ``max_px`` may be exceeded; a RuntimeWarning says so).

    Returns:
        Strictly increasing int64 times, the trajectory's first and last time included.

    Raises:
        PanoScanError: a non-positive ``max_px``, rates out of order or a malformed trajectory.
    """
    if not (math.isfinite(max_px) and max_px > 0):
        raise PanoScanError(f"max_px must be a positive number of pixels, got {max_px}")
    if not (math.isfinite(min_rate_hz) and min_rate_hz > 0):
        raise PanoScanError(f"min_rate_hz must be > 0, got {min_rate_hz}")
    if not (math.isfinite(max_rate_hz) and min_rate_hz <= max_rate_hz <= 500_000.0):
        raise PanoScanError(f"max_rate_hz must be in [min_rate_hz = {min_rate_hz}, 500000], got {max_rate_hz}")
    t_us, speed = _segment_speed(trajectory)
    gain = max_flow_gain(camera)
    need = speed * gain / max_px  # frames per second each segment needs
    if np.any(need > max_rate_hz):
        warnings.warn(f"the scan needs up to {need.max():.0f} frames/s for max_px = {max_px}; capped at "
                      f"max_rate_hz = {max_rate_hz:.0f}, so some frames move more than {max_px} px",
                      RuntimeWarning, stacklevel=2)
    rate = np.clip(need, min_rate_hz, max_rate_hz)
    t_s = (t_us - t_us[0]).astype(np.float64) * 1e-6
    budget = np.concatenate([[0.0], np.cumsum(rate * np.diff(t_s))])  # frames "used" up to each sample
    n = max(1, math.ceil(budget[-1] - 1e-9))
    targets = np.linspace(0.0, budget[-1], n + 1)
    times = np.rint(np.interp(targets, budget, t_s) * 1e6).astype(np.int64) + t_us[0]
    times = np.unique(np.concatenate([times, [t_us[0], t_us[-1]]]))
    # Rounding to whole microseconds can push an interval slightly over one frame's budget: split those.
    for _ in range(16):
        used = np.interp((times - t_us[0]).astype(np.float64) * 1e-6, t_s, budget)
        bad = np.nonzero(np.diff(used) > 1.0 + 1e-9)[0]
        bad = bad[times[bad + 1] - times[bad] > 1]
        if not len(bad):
            break
        times = np.unique(np.concatenate([times, (times[bad] + times[bad + 1]) // 2]))
    return times.astype(np.int64)


def expected_frame_count(trajectory: Any, camera: Any, **kwargs: Any) -> int:
    """Number of frames :func:`plan_render_times` plans for this trajectory and camera (same keywords)."""
    return int(len(plan_render_times(trajectory, camera, **kwargs)))
