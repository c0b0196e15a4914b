"""CMax-SLAM (Guo & Gallego, T-RO 2024) and CMax-SLAM + SMT mapping: rotational event-camera SLAM baselines.

``cmax-slam-smt`` is the paper's second baseline: CMax-SLAM's trajectory (front-end angular velocities by
contrast maximisation, back-end rotation-spline refinement on the panoramic image of warped events) and an
SMT-style intensity map (per-pixel EKF on the log-intensity gradient, Poisson integration). ``cmax-slam``
returns the panoramic IWE itself (a diagnostic row). A Python reimplementation written from the papers and
the original's documented behaviour; modules: :mod:`.kernels` (numba loops), :mod:`.frontend`,
:mod:`.spline`, :mod:`.backend`, :mod:`.smt`, :mod:`.method` (configs and the plugins).
"""

from baselines.cmax_slam.method import CMaxSLAM, CMaxSLAMConfig, CMaxSLAMSMT, CMaxSLAMSMTConfig

__all__ = ["CMaxSLAM", "CMaxSLAMConfig", "CMaxSLAMSMT", "CMaxSLAMSMTConfig"]
