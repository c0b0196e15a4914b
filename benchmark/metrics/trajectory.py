"""Trajectory metric: RMSE of the rotation error (degrees) of an estimated camera orientation.

Definition. Let ``t_i`` be the estimate's sample times that lie inside the reference's time range (the
reference is slerped there; nothing is extrapolated), ``R_i`` the estimated and ``Q_i`` the reference
camera-to-world rotations. The error of sample i is the geodesic angle

    e_i = angle(Q_i^T R_i) = 2 atan2(|vec(q)|, |w(q)|) of the relative quaternion,

and ``rotation_rmse = sqrt(mean_i e_i^2)`` in degrees, range [0, 180], lower is better.

Global alignment (``align="global"``). A method that estimates its own orientation fixes its own world
frame (usually its first pose), so its poses differ from the reference by a constant *world-frame* rotation:
``R_i ~ R0 Q_i`` (left multiplication; a right factor would be a camera-frame, hand-eye offset, which
cannot occur here: the camera is the same). The aligned error is ``angle(Q_i^T R0^T R_i) =
angle(R0^T D_i)`` with ``D_i = R_i Q_i^T``, so the R0 minimising the RMSE is the L2 geodesic (Karcher) mean
of the ``D_i``; it is found by Gauss-Newton iterations started from the chordal mean (the SVD projection
of ``sum D_i`` onto SO(3), as in Kabsch). :func:`rotation_errors` returns both values and R0.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from benchmark.metrics.base import Metric
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["ALIGNS", "rotation_rmse", "rotation_errors", "ROTATION_RMSE", "ROTATION_RMSE_GLOBAL"]

ALIGNS: tuple[str, ...] = ("none", "global")


def _check_traj(t_us: np.ndarray, q: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_us)
    qq = np.asarray(q, dtype=np.float64)
    if t.ndim != 1 or qq.ndim != 2 or qq.shape != (t.shape[0], 4):
        raise PanoScanError(f"{name} trajectory needs t [N] and q [N, 4], got shapes {t.shape} and {qq.shape}")
    if t.shape[0] == 0:
        raise PanoScanError(f"{name} trajectory is empty")
    if not (np.all(np.isfinite(t.astype(np.float64))) and np.all(np.isfinite(qq))):
        raise PanoScanError(f"{name} trajectory has non-finite values")
    if np.any(np.diff(t.astype(np.float64)) <= 0):
        raise PanoScanError(f"{name} trajectory times must be strictly increasing")
    n = np.linalg.norm(qq, axis=1)
    if np.any(n < 1e-12):
        raise PanoScanError(f"{name} trajectory has a zero quaternion")
    return t, qq / n[:, None]


def _project_so3(A: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _karcher_mean(D: np.ndarray, iterations: int = 20) -> np.ndarray:
    """L2 geodesic mean of rotations ``D [N, 3, 3]`` (Gauss-Newton from the chordal mean)."""
    from panoscan.geometry import so3_exp, so3_log

    R0 = _project_so3(D.sum(axis=0))
    for _ in range(iterations):
        step = so3_log(np.swapaxes(R0, -1, -2)[None] @ D).mean(axis=0)
        R0 = R0 @ so3_exp(step)
        if np.linalg.norm(step) < 1e-13:
            break
    return R0


def rotation_errors(t_us_est: np.ndarray, q_est: np.ndarray, t_us_ref: np.ndarray, q_ref: np.ndarray
                    ) -> dict[str, Any]:
    """Per-sample rotation errors without and with the global alignment (see the module docstring).

    Returns:
        ``{"rmse_deg", "rmse_global_deg", "errors_deg" (N,), "errors_global_deg" (N,), "R0" (3 x 3),
        "offset_deg" (angle of R0), "n" (samples used), "t_range_us"}``.

    Raises:
        PanoScanError: malformed trajectories, or no estimate sample inside the reference's time range.
    """
    from panoscan.geometry import interpolate_quats, quat_angle, quat_to_matrix

    te, qe = _check_traj(t_us_est, q_est, "estimated")
    tr, qr = _check_traj(t_us_ref, q_ref, "reference")
    tef, trf = te.astype(np.float64), tr.astype(np.float64)
    inside = (tef >= trf[0]) & (tef <= trf[-1])
    if not inside.any():
        raise PanoScanError(f"the estimated trajectory ({tef[0]:.0f}..{tef[-1]:.0f} us) does not overlap the "
                            f"reference ({trf[0]:.0f}..{trf[-1]:.0f} us)")
    te_in, qe_in = te[inside], qe[inside]
    qr_in = interpolate_quats(tr, qr, te_in) if len(tr) > 1 else np.repeat(qr[:1], len(te_in), axis=0)
    err = np.degrees(quat_angle(qr_in, qe_in))
    Re, Rr = quat_to_matrix(qe_in), quat_to_matrix(qr_in)
    D = Re @ np.swapaxes(Rr, -1, -2)
    R0 = _karcher_mean(D)
    # aligned error: angle(R0^T D_i)
    Ei = np.swapaxes(R0, -1, -2)[None] @ D
    cos = np.clip((np.trace(Ei, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    sin = np.linalg.norm(np.stack([Ei[:, 2, 1] - Ei[:, 1, 2], Ei[:, 0, 2] - Ei[:, 2, 0],
                                   Ei[:, 1, 0] - Ei[:, 0, 1]], axis=-1), axis=-1) / 2.0
    err_g = np.degrees(np.arctan2(sin, cos))
    c0 = np.clip((np.trace(R0) - 1.0) / 2.0, -1.0, 1.0)
    return {"rmse_deg": float(math.sqrt(np.mean(err ** 2))),
            "rmse_global_deg": float(math.sqrt(np.mean(err_g ** 2))),
            "errors_deg": err, "errors_global_deg": err_g, "R0": R0,
            "offset_deg": float(math.degrees(math.acos(c0))), "n": int(inside.sum()),
            "t_range_us": [int(te_in[0]), int(te_in[-1])]}


def rotation_rmse(t_us_est: np.ndarray, q_est: np.ndarray, t_us_ref: np.ndarray, q_ref: np.ndarray, *,
                  align: str = "none") -> float:
    """RMSE (degrees) of the geodesic rotation error of an estimated trajectory against a reference.

    Evaluated at the estimate's times inside the reference's time range (reference slerped there).
    ``align="global"`` first removes the best constant world-frame rotation R0 (``R_est ~ R0 R_ref``, the
    Karcher mean of ``R_est R_ref^T``); see the module docstring. Lower is better, range [0, 180].

    Args:
        t_us_est: [N] estimate times (us), strictly increasing.
        q_est: [N, 4] estimated camera-to-world quaternions (w, x, y, z).
        t_us_ref: [M] reference times (us).
        q_ref: [M, 4] reference quaternions.
        align: ``"none"`` or ``"global"``.
    """
    if align not in ALIGNS:
        raise unknown_name("rotation alignment", align, ALIGNS)
    out = rotation_errors(t_us_est, q_est, t_us_ref, q_ref)
    return out["rmse_deg"] if align == "none" else out["rmse_global_deg"]


def _rotation_rmse_global(t_us_est: np.ndarray, q_est: np.ndarray, t_us_ref: np.ndarray, q_ref: np.ndarray,
                          **kw: Any) -> float:
    """Rotation RMSE (degrees) after removing the best constant world-frame rotation (``align="global"``)."""
    return rotation_rmse(t_us_est, q_est, t_us_ref, q_ref, align="global", **kw)


ROTATION_RMSE = Metric(name="rotation_rmse", fn=rotation_rmse, higher_is_better=False, range=(0.0, 180.0),
                       kind="trajectory", unit="deg")
ROTATION_RMSE_GLOBAL = Metric(name="rotation_rmse_global", fn=_rotation_rmse_global, higher_is_better=False,
                              range=(0.0, 180.0), kind="trajectory", unit="deg")
