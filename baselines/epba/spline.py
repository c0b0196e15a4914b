"""The linear SO(3) spline of EPBA / EMBA: control rotations at uniform knots, left perturbations.

Between knots ``i`` and ``i+1`` (spacing ``dt``) the camera-to-world rotation is

    R(t) = Exp(u phi_i) R_i,   phi_i = Log(R_{i+1} R_i^T),   u = (t - t_i) / dt in [0, 1],

which is the same curve as ``R_i Exp(u Log(R_i^T R_{i+1}))`` (slerp between the knots), written with the
increment on the left. The variables are left (world-frame) perturbations ``R_i <- Exp(d_i) R_i``. To first
order a perturbation of the knots perturbs R(t) on the left by ``theta = A d_i + B d_{i+1}`` with

    A = Exp(u phi) - u J_l(u phi) J_r^{-1}(phi),   B = u J_l(u phi) J_l^{-1}(phi),

(``J_l``, ``J_r`` the left and right Jacobians of SO(3); at phi = 0: A = (1 - u) I, B = u I). These matrices
are what chains an event's Jacobian with respect to its batch rotation to the two knots around it.
"""

from __future__ import annotations

import math

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.geometry import hat, interpolate_quats, matrix_to_quat, quat_to_matrix, so3_exp, so3_log

__all__ = ["knot_times", "knots_from_trajectory", "segment_log", "spline_eval", "left_jacobian",
           "left_jacobian_inv", "retract", "knots_to_trajectory"]

_SMALL = 1e-7


def knot_times(t0_us: int, t1_us: int, dt_s: float) -> np.ndarray:
    """Uniform knot times (int64 us) from ``t0_us`` with spacing ``dt_s``, the last one at or after ``t1_us``."""
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise PanoScanError(f"knot spacing must be a positive number of seconds, got {dt_s}")
    if t1_us < t0_us:
        raise PanoScanError(f"knot range is empty: {t0_us} .. {t1_us} us")
    step = max(int(round(dt_s * 1e6)), 1)
    n = max(int(math.ceil((t1_us - t0_us) / step)), 1) + 1
    return int(t0_us) + step * np.arange(n, dtype=np.int64)


def knots_from_trajectory(t_us: np.ndarray, q: np.ndarray, knots_us: np.ndarray) -> np.ndarray:
    """Control rotations ``[K, 3, 3]`` at the knot times, slerped from a trajectory.

    Rebased so that the first knot is the identity (a change of world frame, which every scene admits).
    """
    R = quat_to_matrix(interpolate_quats(np.asarray(t_us), np.asarray(q, dtype=np.float64), knots_us))
    return np.einsum("ji,kjl->kil", R[0], R)  # R_0^T R_k


def knots_to_trajectory(knots_us: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(t_us int64, q [K, 4])`` of the control rotations (slerp between them is the spline itself)."""
    q = matrix_to_quat(R)
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    return np.asarray(knots_us, dtype=np.int64).copy(), q


def _hat2(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = hat(w)
    return K, K @ K


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian ``J_l(w)`` of SO(3) for rotation vectors ``[..., 3]`` (``J_r(w) = J_l(-w)``)."""
    w = np.asarray(w, dtype=np.float64)
    a = np.linalg.norm(w, axis=-1)[..., None, None]
    K, K2 = _hat2(w)
    small = a < 1e-4
    s = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a * a / 24.0, (1.0 - np.cos(s)) / (s * s))
    c2 = np.where(small, 1.0 / 6.0 - a * a / 120.0, (s - np.sin(s)) / (s * s * s))
    return np.eye(3) + c1 * K + c2 * K2


def left_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian ``J_l^{-1}(w)`` (``J_r^{-1}(w) = J_l^{-1}(-w)``), angles below pi."""
    w = np.asarray(w, dtype=np.float64)
    a = np.linalg.norm(w, axis=-1)[..., None, None]
    K, K2 = _hat2(w)
    small = a < 1e-4
    s = np.where(small, 1.0, a)
    c2 = np.where(small, 1.0 / 12.0 + a * a / 720.0,
                  1.0 / (s * s) - (1.0 + np.cos(s)) / (2.0 * s * np.sin(np.where(small, 1.0, s))))
    return np.eye(3) - 0.5 * K + c2 * K2


def segment_log(R: np.ndarray) -> np.ndarray:
    """``phi_i = Log(R_{i+1} R_i^T)`` for every segment, ``[K - 1, 3]``."""
    return so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2))


def spline_eval(knots_us: np.ndarray, R: np.ndarray, t_us: np.ndarray, *, jacobians: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Rotations of the spline at query times and their Jacobians with respect to the two knots.

    Args:
        knots_us: [K] uniform knot times (K >= 2).
        R: [K, 3, 3] control rotations.
        t_us: [M] query times (clamped to the knots' range).
        jacobians: also return A and B (see the module docstring).

    Returns:
        (Rq [M, 3, 3], seg [M] int64 index i of the left knot, A [M, 3, 3], B [M, 3, 3]).
    """
    kt = np.asarray(knots_us, dtype=np.float64)
    if kt.ndim != 1 or len(kt) < 2 or R.shape != (len(kt), 3, 3):
        raise PanoScanError(f"spline needs >= 2 knots and [K, 3, 3] rotations, got {kt.shape} and {R.shape}")
    tq = np.asarray(t_us, dtype=np.float64)
    dt = kt[1] - kt[0]
    seg = np.clip(np.floor((tq - kt[0]) / dt).astype(np.int64), 0, len(kt) - 2)
    u = np.clip((tq - kt[seg]) / dt, 0.0, 1.0)
    phi = segment_log(R)[seg]
    E = so3_exp(u[:, None] * phi)
    Rq = E @ R[seg]
    if not jacobians:
        return Rq, seg, None, None
    Jlu = left_jacobian(u[:, None] * phi)
    A = E - u[:, None, None] * Jlu @ left_jacobian_inv(-phi)
    B = u[:, None, None] * Jlu @ left_jacobian_inv(phi)
    return Rq, seg, A, B


def retract(R: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Left update of the control rotations: ``R_i <- Exp(delta_i) R_i`` (``delta [K, 3]``); a new array."""
    return so3_exp(np.asarray(delta, dtype=np.float64)) @ R
