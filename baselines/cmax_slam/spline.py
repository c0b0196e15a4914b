"""Rotation splines on SO(3): linear (CMax-SLAM's default) and uniform cubic cumulative B-splines.

Control rotations ``q_c`` (camera-to-world quaternions, w x y z) sit on a uniform knot grid of spacing
``dt_knot`` from ``t0``. Linear: for ``tau = (t - t0) / dt_knot`` in segment ``j = floor(tau)``,
``s = tau - j``, ``R(t) = R_j exp(s log(R_j^T R_{j+1}))`` (control ``c`` at ``t0 + c dt_knot``).
Cubic (cumulative form): ``R(t) = R_j prod_{k=1..3} exp(Bt_k(s) log(R_{j+k-1}^T R_{j+k}))`` with controls
``j..j+3`` (control ``c`` at ``t0 + (c - 1) dt_knot``) and the cumulative basis ``Bt``.

:func:`correction_weights` gives, for each time, the (non-cumulative) basis weights of the controls it
depends on: the back-end models a small world-frame change of the controls, ``R_c <- exp([delta_c]x) R_c``,
by ``R(t) <- exp([sum_c w_c(t) delta_c]x) R(t)``, exact to first order in ``delta`` (exact for equal deltas).
"""

from __future__ import annotations

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.geometry import quat_conjugate, quat_multiply, quat_normalize, quat_to_rotvec, rotvec_to_quat

__all__ = ["DEGREES", "n_controls", "segment", "correction_weights", "evaluate", "control_times"]

DEGREES: tuple[int, ...] = (1, 3)


def _check_degree(degree: int) -> None:
    if degree not in DEGREES:
        raise PanoScanError(f"cmax-slam: spline degree must be one of {DEGREES}, got {degree}")


def n_controls(t_end: float, t0: float, dt_knot: float, degree: int) -> int:
    """Number of controls a spline needs to cover ``[t0, t_end]`` (seconds)."""
    _check_degree(degree)
    n_seg = int(np.floor((t_end - t0) / dt_knot)) + 1
    return n_seg + degree


def control_times(n: int, t0: float, dt_knot: float, degree: int) -> np.ndarray:
    """The times (s) the controls stand for (where a control's weight is largest)."""
    _check_degree(degree)
    off = 0 if degree == 1 else 1
    return t0 + (np.arange(n) - off) * dt_knot


def segment(t: np.ndarray, t0: float, dt_knot: float, n_ctrl: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """First control index ``j`` and local parameter ``s`` in [0, 1] of each time (clamped to the spline)."""
    _check_degree(degree)
    tau = (np.asarray(t, dtype=np.float64) - t0) / dt_knot
    n_seg = n_ctrl - degree
    j = np.clip(np.floor(tau).astype(np.int64), 0, n_seg - 1)
    s = np.clip(tau - j, 0.0, 1.0)
    return j, s


def _basis(s: np.ndarray, degree: int) -> np.ndarray:
    if degree == 1:
        return np.stack([1.0 - s, s], axis=-1)
    s2, s3 = s * s, s * s * s
    return np.stack([(1 - s) ** 3, 3 * s3 - 6 * s2 + 4, -3 * s3 + 3 * s2 + 3 * s + 1, s3], axis=-1) / 6.0


def correction_weights(t: np.ndarray, t0: float, dt_knot: float, n_ctrl: int, degree: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(first control index [N], weights [N, degree + 1]) of the controls each time depends on."""
    j, s = segment(t, t0, dt_knot, n_ctrl, degree)
    return j, _basis(s, degree)


def evaluate(ctrl_q: np.ndarray, t: np.ndarray, t0: float, dt_knot: float, degree: int) -> np.ndarray:
    """Rotations (quaternions [N, 4]) of the spline at times ``t`` (s)."""
    q = np.asarray(ctrl_q, dtype=np.float64)
    n = q.shape[0]
    if n < degree + 1:
        raise PanoScanError(f"cmax-slam: a degree-{degree} spline needs >= {degree + 1} controls, got {n}")
    j, s = segment(t, t0, dt_knot, n, degree)
    if degree == 1:
        rel = quat_multiply(quat_conjugate(q[j]), q[j + 1])
        return quat_normalize(quat_multiply(q[j], rotvec_to_quat(s[:, None] * quat_to_rotvec(rel))))
    s2, s3 = s * s, s * s * s
    cum = np.stack([(5 + 3 * s - 3 * s2 + s3), (1 + 3 * s + 3 * s2 - 2 * s3), s3], axis=-1) / 6.0
    out = q[j]
    for k in range(1, 4):
        rel = quat_multiply(quat_conjugate(q[j + k - 1]), q[j + k])
        out = quat_multiply(out, rotvec_to_quat(cum[:, k - 1:k] * quat_to_rotvec(rel)))
    return quat_normalize(out)
