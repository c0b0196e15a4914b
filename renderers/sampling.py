"""Planned render times for a rotating camera (ESIM-style adaptive sampling, decided before rendering).

For a purely rotating camera the image motion does not depend on scene depth. Between two trajectory
samples the renderer slerps, so the camera turns about one fixed axis of its own frame at a constant rate:
``R(s) = R_i exp(s r)`` with ``r`` the body-frame rotation vector of ``R_i^T R_{i+1}``. A world direction
seen at bearing b then moves as db/ds = -r x b, and its pixel as ``|M(b) r|``, where M(b) = d pixel / d
(small rotation) is the 2 x 3 Jacobian of the lens projection (distortion included). So no pixel moves more
than ``F(r) = max over the sensor of |M(b) r|`` along that segment: :func:`flow_speeds` evaluates F for
every segment; :func:`plan_render_times` places frames so that the motion between consecutive frames
stays <= ``max_px`` (v2e's and ESIM's rule: the largest flow between frames), and at least
``min_rate_hz`` frames per second.

How close to the real largest flow: F is the maximum of ``|M r|`` over a grid of points spanning the
sensor edge to edge, raised by 2 % for what lies between the grid points (the motion of a pixel varies
smoothly over the sensor). The segments' directions differ (wobble, pitch moves), so F is evaluated for
each; most grid points are skipped by a bound that cannot change the maximum (:func:`flow_speeds`).
"""

from __future__ import annotations

import functools
import json
import math
import warnings
from typing import Any, NamedTuple

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["max_flow_gain", "flow_speeds", "plan_render_times", "expected_frame_count", "DEFAULT_MAX_PX",
           "DEFAULT_MIN_RATE_HZ", "DEFAULT_MAX_RATE_HZ"]

#: The largest image motion (pixels) of any sensor pixel between two rendered frames: v2e's rule (its
#: ``--auto_timestamp_resolution``); ESIM samples at 0.5. The generator's default (``GenerateConfig.max_px``).
DEFAULT_MAX_PX = 1.0

#: Lowest frame rate even when the camera barely moves: a 10 ms grid keeps the simulator's low-pass and
#: noise processes (v2e cutoffs of tens to hundreds of Hz) sampled finely enough.
DEFAULT_MIN_RATE_HZ = 100.0
#: Highest frame rate (10 us): far above any scan speed the presets draw (1000 deg/s on a 1280 px sensor
#: needs about 40 kHz at 0.5 px); above it ``max_px`` is no longer guaranteed (a warning says so).
DEFAULT_MAX_RATE_HZ = 100_000.0
_GAIN_MARGIN = 1.02
_GRID = 129
#: Grid points per tile side in :func:`flow_speeds`' pruning.
_TILE = 8


def _flow_jacobians(camera: Any, grid: int) -> tuple[np.ndarray, tuple[int, int]]:
    """(M [ny * nx, 2, 3], (ny, nx)): pixel motion per small body rotation at a grid of sensor points."""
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
        p_plus, _ = camera.project(b @ so3_exp(e).T)
        p_minus, _ = camera.project(b @ so3_exp(-e).T)
        cols.append((p_plus - p_minus) / (2 * eps))
    M = np.stack(cols, axis=-1)
    if not np.all(np.isfinite(M)):
        raise PanoScanError("cannot bound the image motion of this camera: its projection is not finite over the "
                            "sensor")
    return M, (len(ys), len(xs))


def _gains(camera: Any, grid: int) -> _Gains:
    """The flow matrices ``B = M^T M`` of a camera on its grid (cached by the camera's content)."""
    return _gains_of(json.dumps(camera.to_dict(), sort_keys=True), grid)


@functools.lru_cache(maxsize=8)
def _gains_of(camera_json: str, grid: int) -> _Gains:
    """:func:`_gains` of the camera ``camera_json`` describes (its content, so equal cameras share it)."""
    from panoscan.geometry import Camera

    camera = Camera.from_dict(json.loads(camera_json))
    M, shape = _flow_jacobians(camera, grid)
    B = np.einsum("nik,nil->nkl", M, M)  # |M r|^2 = r^T B r
    gain = float(np.sqrt(max(float(np.linalg.eigvalsh(B)[:, -1].max()), 0.0)))
    if not (math.isfinite(gain) and gain > 0):
        raise PanoScanError(f"cannot bound the image motion of this camera (gain {gain})")
    # Tiles of _TILE x _TILE grid points; each gets a centre point c and the Loewner bound
    # B_n <= B_c + lam I for its points n, so r^T B_n r <= r^T B_c r + lam |r|^2 for every r.
    ny, nx = shape
    index = np.arange(ny * nx).reshape(ny, nx)
    tiles, centres, lams = [], [], []
    for y0 in range(0, ny, _TILE):
        for x0 in range(0, nx, _TILE):
            members = index[y0:y0 + _TILE, x0:x0 + _TILE]
            c = int(members[members.shape[0] // 2, members.shape[1] // 2])
            members = members.ravel()
            tiles.append(members)
            centres.append(c)
            lams.append(max(float(np.linalg.eigvalsh(B[members] - B[c])[:, -1].max()), 0.0))
    return _Gains(B.reshape(-1, 9), gain, tiles, B[centres].reshape(-1, 9), np.array(lams))


class _Gains(NamedTuple):
    """A camera's flow matrices on the grid, grouped in tiles (see :func:`_gains_of`)."""

    B: np.ndarray  # [n, 9]
    gain: float
    tiles: list[np.ndarray]  # grid indices of each tile
    B_centre: np.ndarray  # [tiles, 9]
    lam: np.ndarray  # [tiles]


def max_flow_gain(camera: Any, *, grid: int = _GRID) -> float:
    """Largest pixel speed per unit angular speed over the sensor and every rotation axis (pixels per radian).

    Evaluated on a ``grid`` x ``grid`` lattice of points spanning the sensor edge to edge (or every pixel
    edge and centre of a smaller sensor) by central differences of ``camera.project``; then raised by 2 %.
    """
    return _gains(camera, int(grid)).gain * _GAIN_MARGIN


def flow_speeds(camera: Any, rotvec: np.ndarray, *, grid: int = _GRID) -> np.ndarray:
    """Largest pixel motion over the sensor for each body-frame rotation vector (pixels), raised by 2 %.

    Args:
        camera: the :class:`panoscan.geometry.Camera`.
        rotvec: [N, 3] rotation vectors in the camera frame (radians; a rate in rad/s gives pixels/s).
        grid: sensor points per side at which the motion is evaluated (as :func:`max_flow_gain`).

    Returns:
        float64 [N]: ``1.02 * max over the grid of |M r|``, the same as evaluating every grid point; tiles
        of points whose Loewner bound cannot beat the best tile centre are skipped.
    """
    r = np.asarray(rotvec, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 3 or not np.all(np.isfinite(r)):
        raise PanoScanError(f"rotvec must be a finite [N, 3] array, got shape {r.shape}")
    g = _gains(camera, int(grid))
    out = np.empty(len(r))
    for i in range(0, len(r), 4096):
        rr = r[i:i + 4096]
        Q = np.einsum("mk,ml->mkl", rr, rr).reshape(-1, 9)
        at_centre = Q @ g.B_centre.T  # [m, tiles]: values at grid points, so their max is a lower bound
        best = at_centre.max(axis=1)
        maybe = at_centre + np.sum(rr * rr, axis=1)[:, None] * g.lam[None, :] > best[:, None]
        for t in np.nonzero(maybe.any(axis=0))[0]:
            rows = np.nonzero(maybe[:, t])[0]
            best[rows] = np.maximum(best[rows], (Q[rows] @ g.B[g.tiles[t]].T).max(axis=1))
        out[i:i + 4096] = np.sqrt(np.maximum(best, 0.0))
    return out * _GAIN_MARGIN


def _segment_rotvecs(trajectory: Any) -> tuple[np.ndarray, np.ndarray]:
    """(t_us [N], body-frame rotation vectors [N - 1, 3] of the slerp segments between the samples)."""
    from panoscan.geometry.rotations import quat_conjugate, quat_multiply, quat_to_rotvec

    t_us = np.asarray(trajectory.t_us, dtype=np.int64)
    q = np.asarray(trajectory.q, dtype=np.float64)
    if t_us.ndim != 1 or len(t_us) < 2 or q.shape != (len(t_us), 4):
        raise PanoScanError(f"trajectory needs t_us [N >= 2] and q [N, 4], got {t_us.shape} and {q.shape}")
    if np.any(np.diff(t_us) <= 0):
        raise PanoScanError("trajectory times must be strictly increasing")
    return t_us, quat_to_rotvec(quat_multiply(quat_conjugate(q[:-1]), q[1:]))


def plan_render_times(trajectory: Any, camera: Any, *, max_px: float = DEFAULT_MAX_PX,
                      min_rate_hz: float = DEFAULT_MIN_RATE_HZ,
                      max_rate_hz: float = DEFAULT_MAX_RATE_HZ) -> np.ndarray:
    """Render times (int64 us) such that no pixel moves more than ``max_px`` between consecutive frames.

    Args:
        trajectory: a :class:`panoscan.trajectories.Trajectory` (uses ``t_us`` and ``q``: frames are rendered
            at slerped rotations between its samples, so the slerp's motion is what is bounded).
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
    t_us, rotvec = _segment_rotvecs(trajectory)
    dt_s = np.diff(t_us).astype(np.float64) * 1e-6
    need = flow_speeds(camera, rotvec) / dt_s / max_px  # frames per second each segment needs
    if np.any(need > max_rate_hz):
        warnings.warn(f"the scan needs up to {need.max():.0f} frames/s for max_px = {max_px}; capped at "
                      f"max_rate_hz = {max_rate_hz:.0f}, so some frames move more than {max_px} px",
                      RuntimeWarning, stacklevel=2)
    rate = np.clip(need, min_rate_hz, max_rate_hz)
    budget = np.concatenate([[0.0], np.cumsum(rate * dt_s)])  # frames "used" up to each sample
    # Frames fall on whole microseconds, so an interval may come out up to 1 us longer than planned. Where
    # that pushes one over a frame's budget (about half of them, when the rate is not a whole number of
    # microseconds per frame), plan again at a rate raised by that much rather than split them in two.
    raised = np.minimum(rate * (1.0 + rate * 1e-6), max_rate_hz)
    t_s = (t_us - t_us[0]).astype(np.float64) * 1e-6
    for plan_rate in (rate, raised):
        times = _place(t_us, t_s, np.concatenate([[0.0], np.cumsum(plan_rate * dt_s)]))
        bad = _over_budget(t_us, t_s, times, budget)
        if not len(bad):
            return times
    for _ in range(16):  # should rounding still push an interval over: split it
        times = np.unique(np.concatenate([times, (times[bad] + times[bad + 1]) // 2]))
        bad = _over_budget(t_us, t_s, times, budget)
        if not len(bad):
            break
    return times.astype(np.int64)


def _place(t_us: np.ndarray, t_s: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """Whole-microsecond times one unit of ``plan`` (cumulative frames at the samples ``t_s``) apart, ends included."""
    n = max(1, math.ceil(plan[-1] - 1e-9))
    times = np.rint(np.interp(np.linspace(0.0, plan[-1], n + 1), plan, t_s) * 1e6).astype(np.int64) + t_us[0]
    return np.unique(np.concatenate([times, [t_us[0], t_us[-1]]]))


def _over_budget(t_us: np.ndarray, t_s: np.ndarray, times: np.ndarray, budget: np.ndarray) -> np.ndarray:
    """Indices of the intervals (longer than 1 us) that use more than one frame of ``budget``."""
    used = np.interp((times - t_us[0]).astype(np.float64) * 1e-6, t_s, budget)
    bad = np.nonzero(np.diff(used) > 1.0 + 1e-9)[0]
    return bad[times[bad + 1] - times[bad] > 1]


def expected_frame_count(trajectory: Any, camera: Any, **kwargs: Any) -> int:
    """Number of frames :func:`plan_render_times` plans for this trajectory and camera (same keywords)."""
    return int(len(plan_render_times(trajectory, camera, **kwargs)))
