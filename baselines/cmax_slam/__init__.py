"""CMax-SLAM (Guo & Gallego, T-RO 2024) and CMax-SLAM + SMT mapping: rotational event-camera SLAM baselines.

``cmax-slam-smt`` is the paper's second baseline: CMax-SLAM's trajectory (front-end angular velocities by
contrast maximisation, back-end rotation-spline refinement on the panoramic image of warped events) and an
SMT-style intensity map (per-pixel EKF on the log-intensity gradient, Poisson integration). ``cmax-slam``
returns the panoramic IWE itself (a diagnostic row). A Python reimplementation written from the papers and
the original's documented behaviour; modules: :mod:`.kernels` (numba loops), :mod:`.frontend`,
:mod:`.spline`, :mod:`.backend`, :mod:`.smt`, :mod:`.method` (configs, the pipeline and the plugins).

The tracking alone is a front-end any method can call (EPBA / EMBA's ``front_end="cmax-slam"``), with the
signature of :func:`baselines.es_icp.estimate`:

    from baselines.cmax_slam import estimate
    t_us, q = estimate(scene)                                   # front-end + back-end, no GT poses
    t_us, q = estimate(events, camera, {"trajectory_rate_hz": 500})
"""

from baselines.cmax_slam.method import (
    CMaxSLAM,
    CMaxSLAMConfig,
    CMaxSLAMSMT,
    CMaxSLAMSMTConfig,
    estimate,
    track,
)

__all__ = ["CMaxSLAM", "CMaxSLAMConfig", "CMaxSLAMSMT", "CMaxSLAMSMTConfig", "estimate", "track"]
