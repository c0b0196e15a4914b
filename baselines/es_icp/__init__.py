"""ES-ICP: rotation-only tracking of an event camera by point-to-line ICP on the unit sphere (after EROAM).

The front-end any method can call (E2Pano's default, EPBA's initialisation, ``capture --poses es-icp``):

    from baselines.es_icp import estimate, EsIcpConfig
    t_us, q = estimate(scene)                         # a benchmark.api.Scene or panoscan.format.Scene
    t_us, q = estimate(events, camera, {"frame_events": 1000})   # a structured event array + its Camera

Signature (stable): ``estimate(scene_or_events, camera=None, config=None) -> (t_us, q)`` with ``t_us`` int64
``[N]`` strictly increasing (the mid time of each event frame, microseconds) and ``q`` float64 ``[N, 4]``
(w, x, y, z) camera-to-world, ``q[0]`` the identity: the world frame is the camera at the first frame, so
compare with a reference only after a global (gauge) alignment. ``config`` is an :class:`EsIcpConfig`, a
dict of its fields, or None (defaults). :func:`run` returns the same trajectory with per-frame diagnostics
(inliers, iterations, failures, keyframes, timings).

The pipeline (EROAM, Xing et al. 2025; written from the paper's description, no code copied):

1. Events are cut into frames of ``frame_events`` (1500) consecutive events; each event's undistorted unit
   bearing comes from the camera's per-pixel table (:meth:`panoscan.geometry.Camera.bearings`).
2. Motion compensation: each bearing is rotated to the frame's mid time with the last body angular velocity
   (from the last two poses), ``exp(hat(omega) (t - t_mid)) b``.
3. Constant-velocity guess ``R_last exp(hat(omega) dt)``, then point-to-line ICP against the map: 5 nearest
   map points, a line through them (centroid and principal direction: the SVD of the centred points),
   residual ``d x (R b - p0)``, Gauss-Newton (<= 8 iterations, stop when ``|delta| < 5e-6``, at least 10
   inliers, else the frame keeps the guess and counts as failed).
4. A frame that turned ``keyframe_deg`` (1.5) from the last keyframe adds its world points to the map through
   regional density control (5-deg latitude/longitude cells, capacity ``600 cos(lat)``, first come first
   kept) and the k-d tree is rebuilt (not updated) over the map points near the view.

The k-d tree is this package's own numba tree (:mod:`baselines.es_icp.kdtree`), queried from inside the ICP
kernel; tests/perf/perf_es_icp.py compares it with scipy's cKDTree (and pykdtree when installed).

Method plugin: ``es-icp-accumulate`` (:mod:`baselines.es_icp.method`) maps the events with this trajectory.
"""

from baselines.es_icp.config import EsIcpConfig
from baselines.es_icp.core import (
    body_rate,
    cell_index,
    compensate,
    density_capacity,
    density_filter,
    event_bearings,
    frame_bounds,
    icp_align,
    predict,
    select_cap,
)
from baselines.es_icp.frontend import EsIcpResult, SphereMap, camera_radius, estimate, run
from baselines.es_icp.kdtree import KDTree, build_kdtree, knn_batch

__all__ = ["estimate", "run", "EsIcpConfig", "EsIcpResult", "SphereMap", "camera_radius",
           "event_bearings", "frame_bounds", "compensate", "predict", "body_rate", "icp_align",
           "density_capacity", "cell_index", "density_filter", "select_cap", "KDTree", "build_kdtree",
           "knn_batch"]
