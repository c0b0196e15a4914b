"""Gauge alignment: bring a method's own world frame onto the ground truth's before full-reference scoring.

A method that estimates its trajectory from events fixes its own world frame (its first pose is its
identity), while a scene's world frame starts wherever the scan began. Both frames describe the same
camera, so they differ by one constant *world-frame* rotation ``R0``:

    R_est(t) ~ R0 R_gt(t)       hence      d_est = R0 d_gt

for the same physical direction, and the method's panorama satisfies ``I_est(R0 d) = I_gt(d)``.

:func:`fit_gauge` estimates ``R0`` by least squares on SO(3) over time-matched poses (the L2 geodesic mean
of ``R_est(t_i) R_gt(t_i)^T`` at the estimate's sample times inside the ground truth's time range, the GT
slerped there): it is :func:`benchmark.metrics.trajectory.rotation_errors`' ``R0``. :func:`to_gt_frame`
re-samples the method's luma and mask into the ground-truth frame, ``I(d) = I_est(R0 d)`` =
``rotate_pano(I_est, R0^T)`` (bilinear, wrapping in longitude). The mask is re-sampled conservatively
(:func:`panoscan.geometry.rotate_mask`): a ground-truth pixel is valid only when every method pixel its
bilinear sample draws on is valid, so values a method marked invalid never leak into the scored region.

The ground-truth trajectory serves the scoring only, never the method. A method that uses GT poses, or
that returns no trajectory, is scored in the frame it returned (which must be the ground truth's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name

__all__ = ["GAUGES", "DEFAULT_GAUGE", "GaugeFit", "check_gauge", "gauge_applies", "fit_gauge", "to_gt_frame",
           "align_to_gt"]

#: ``trajectory``: align a method's own trajectory's frame onto the ground truth; ``none``: score as returned.
GAUGES: tuple[str, ...] = ("trajectory", "none")
DEFAULT_GAUGE = "trajectory"


@dataclass(frozen=True, eq=False)
class GaugeFit:
    """The fitted world-frame rotation between a method's frame and the ground truth's.

    Attributes:
        R0: 3 x 3 rotation with ``R_est ~ R0 R_gt`` (maps GT-frame directions to the method's frame).
        rotvec_deg: R0 as an axis-angle vector (axis * angle, degrees).
        angle_deg: R0's rotation angle (degrees, in [0, 180]).
        residual_rmse_deg: RMSE of the pose errors left after the alignment (degrees).
        n_poses: how many of the method's poses entered the fit.
    """

    R0: np.ndarray
    rotvec_deg: np.ndarray
    angle_deg: float
    residual_rmse_deg: float
    n_poses: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-able record (what the result file stores under ``gauge``)."""
        return {"mode": "trajectory", "R0_axis_angle_deg": [round(float(x), 6) for x in self.rotvec_deg],
                "R0_angle_deg": round(self.angle_deg, 6),
                "residual_rmse_deg": round(self.residual_rmse_deg, 6), "n_poses": self.n_poses}


def check_gauge(mode: str) -> str:
    """``mode`` when it is one of :data:`GAUGES`.

    Raises:
        PanoScanError: naming the known modes (with a did-you-mean).
    """
    if mode not in GAUGES:
        raise unknown_name("gauge", mode, GAUGES)
    return mode


def gauge_applies(mode: str, *, has_trajectory: bool, uses_gt_poses: bool, has_gt_poses: bool) -> bool:
    """Whether a reconstruction is re-expressed in the ground-truth frame before full-reference scoring.

    True for ``mode="trajectory"`` when the method returned its own trajectory, does not use GT poses (a
    GT-pose method already works in the GT frame) and the scene has ground-truth poses to align to.
    """
    return check_gauge(mode) == "trajectory" and has_trajectory and not uses_gt_poses and has_gt_poses


def fit_gauge(t_us_est: np.ndarray, q_est: np.ndarray, t_us_ref: np.ndarray, q_ref: np.ndarray) -> GaugeFit:
    """Least-squares world-frame rotation ``R0`` (``R_est ~ R0 R_ref``) over time-matched poses.

    Args:
        t_us_est: [N] the method's pose times (int64 us, strictly increasing).
        q_est: [N, 4] its camera-to-world quaternions (w, x, y, z) in its own world frame.
        t_us_ref: [M] the ground-truth pose times.
        q_ref: [M, 4] the ground-truth quaternions.

    Raises:
        PanoScanError: malformed trajectories, or none of the method's poses lies in the GT's time range.
    """
    from benchmark.metrics.trajectory import rotation_errors
    from panoscan.geometry import so3_log

    out = rotation_errors(t_us_est, q_est, t_us_ref, q_ref)
    R0 = np.asarray(out["R0"], dtype=np.float64)
    rv = np.degrees(so3_log(R0))
    return GaugeFit(R0=R0, rotvec_deg=rv, angle_deg=float(np.linalg.norm(rv)),
                    residual_rmse_deg=float(out["rmse_global_deg"]), n_poses=int(out["n"]))


def to_gt_frame(luma: np.ndarray, mask: np.ndarray | None, R0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A method's luma and mask re-sampled into the ground-truth frame (new arrays).

    ``luma_gt(d) = luma(R0 d)`` bilinearly (wrapping in longitude, clamped at the poles), clipped to [0, 1],
    float32; the mask conservatively (:func:`panoscan.geometry.rotate_mask`; None counts as all valid and
    gives an all-True mask).

    Args:
        luma: H x W luma in the method's frame.
        mask: H x W bool validity in the method's frame, or None (all valid).
        R0: the fitted rotation (:attr:`GaugeFit.R0`).
    """
    from panoscan.geometry import rotate_mask, rotate_pano

    L = np.asarray(luma)
    RT = np.asarray(R0, dtype=np.float64).T
    out = np.clip(rotate_pano(L.astype(np.float64), RT, order=1), 0.0, 1.0).astype(np.float32)
    if mask is None:
        return out, np.ones(L.shape, dtype=bool)
    m = np.asarray(mask)
    if m.shape != L.shape:
        raise PanoScanError(f"mask has shape {m.shape}, expected the luma's shape {L.shape}")
    return out, rotate_mask(m, RT)


def align_to_gt(luma: np.ndarray, mask: np.ndarray | None, trajectory: tuple[np.ndarray, np.ndarray],
                gt_trajectory: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, GaugeFit]:
    """Fit the gauge from the trajectories and re-sample luma and mask into the ground-truth frame.

    Returns:
        (luma float32 H x W, mask bool H x W, the fit).
    """
    fit = fit_gauge(trajectory[0], trajectory[1], gt_trajectory[0], gt_trajectory[1])
    aligned, m = to_gt_frame(luma, mask, fit.R0)
    return aligned, m, fit
