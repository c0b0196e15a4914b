"""The ``cmax-slam`` and ``cmax-slam-smt`` plugins: configuration, budgets and the pipeline's stages.

Stages (timed, in the result's timings): ``load`` (events, bearings), ``front_end`` (angular velocities,
:mod:`.frontend`), ``back_end`` (the refined rotation spline, :mod:`.backend`), ``mapping`` (the panoramic
IWE for ``cmax-slam``; the per-pixel EKF for ``cmax-slam-smt``, :mod:`.smt`) and, for SMT, ``integration``
(Poisson solve and display). Neither plugin reads the ground-truth poses: each returns its own trajectory
(first pose the identity, sampled at ``trajectory_rate_hz``) and its image in that frame.

Budgets: a scene with more than ``max_events`` events is refused before any work, and a run that passes
``time_budget_s`` CPU seconds of its process (``time.process_time``: on a shared machine wall time measures
the neighbours; the harness's ``--timeout`` is the wall-clock limit) raises (a killed run keeps nothing).
The defaults finish a quick-preset scene inside 5 minutes: quick20 scene_000003 (davis240, 2.7 M events,
7.6 s, 180 deg) took 136 s wall end to end (front-end 46 s, back-end 83 s, mapping 3 s) on the shared
2-core machine under load ~16, single-threaded; since the back-end's fixes for scans that stop (issue 21,
:mod:`.backend`), 55 s (front-end 35 s, back-end 15 s) and scene_000000 (8.4 M events, 8.2 s) 63 s
(front-end 16 s, back-end 44 s) on the machine nearly idle, with rotation RMSEs after the gauge fit of
0.109 and 0.047 deg (were 0.112 and 1.56).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import PanoScanError

__all__ = ["CMaxSLAMConfig", "CMaxSLAMSMTConfig", "CMaxSLAM", "CMaxSLAMSMT", "estimate", "track",
           "sample_trajectory", "packet_size", "still_span_s", "frontend_margin", "support_mask", "backend_height"]


def packet_size(width: int, height: int, events_per_pixel: float) -> int:
    """Events per front-end packet: ``events_per_pixel`` times the sensor's pixel count (>= 200).

    0.25 events per pixel reproduces the original's smallest settings on both of its datasets (ECD's
    240 x 180: 10 k; ECRot's 640 x 480-class scenes: 70 k); textured scenes support more. The rule holds on
    small sensors too (the 64 x 48 test scene: 1536 events; fewer make the contrast too noisy to follow
    the motion), because the front-end's "still" test is relative to the scene's event rate
    (:func:`still_span_s`), not the original's fixed ``10 dt``, which calls every packet of a sparse scan
    still.
    """
    return max(200, int(round(events_per_pixel * width * height)))


def still_span_s(n_packet: int, n_events: int, duration_s: float, dt_s: float, factor: float) -> float:
    """A packet spanning longer than this (s) is "still" (omega = 0).

    The original's rule is ``factor * dt``: on its dense sensors a packet spans about ``dt`` while the camera
    moves. On a sparse scan (a small sensor, a low-texture scene) a moving camera's packet spans ``N / rate``
    (``rate`` = the scene's mean event rate), which may exceed ``factor * dt`` for every packet. So the limit
    is ``factor * max(dt, N / rate)``: a packet is still when its events came ``factor`` times slower than
    expected. It is the original's whenever ``N / rate <= dt``.
    """
    rate = n_events / max(duration_s, 1e-6)
    return float(factor) * max(float(dt_s), n_packet / rate)


def frontend_margin(width: int, height: int, requested: int) -> int:
    """Pixels added on each side of the front-end's IWE: ``requested``, or when -1, ``ceil(min(W, H) / 8)``.

    Without a margin, events warped just outside the sensor drop out of the IWE and the variance favours
    keeping border events in: a bias toward small omega, strong on small sensors (the 64 x 48 test scene's
    median omega error: 28 deg/s without, 5.7 deg/s with 6 px, at 20 deg/s of motion).
    """
    if requested >= 0:
        return int(requested)
    return int(math.ceil(min(width, height) / 8))


def backend_height(fx: float, requested: int) -> int:
    """The back-end panorama's height: ``requested`` or, when 0, the sensor's angular resolution.

    Auto: ``pi * fx`` rows (one panorama pixel per sensor pixel at the centre), a multiple of 16 in
    [64, 1024] (the original uses 512 for its 240 x 180 synthetic data).
    """
    if requested:
        return int(requested)
    return int(min(1024, max(64, 16 * round(math.pi * fx / 16))))


@dataclass(frozen=True)
class CMaxSLAMConfig:
    """Parameters of CMax-SLAM (defaults from the original's launch files where it has them).

    Attributes:
        events_per_pixel: front-end packet size per sensor pixel (:func:`packet_size`).
        packet_dt_s: spacing of the front-end's angular velocities (s).
        batch: events per mini-batch sharing one warp (front-end and back-end).
        frontend_sigma: Gaussian blur of the sensor IWE (pixels).
        frontend_max_iter: optimiser iterations (and evaluations) per packet.
        max_span_factor: a packet spanning more than this many times ``max(packet_dt_s, N / mean rate)``
            gets omega = 0 (:func:`still_span_s`); the back-end's controls whose events come at less than
            that packet's rate follow their predecessor (:func:`.backend.moving_controls`).
        frontend_margin: pixels around the front-end's IWE (-1: :func:`frontend_margin`'s rule).
        spline_degree: 1 (linear) or 3 (cubic) rotation spline.
        dt_knot: knot spacing (s).
        window_s: back-end sliding window (s).
        stride_s: back-end window stride (s).
        backend_pano_height: back-end panorama height (0: :func:`backend_height`).
        backend_sigma: Gaussian blur of the panoramic IWE (pixels).
        backend_sample: the back-end uses every n-th event.
        backend_max_iter: optimiser iterations (and evaluations) per window.
        min_event_rate: windows below this event rate (ev/s) are not refined.
        max_update_times: a global-map pixel freezes after this many field-of-view checks (every 0.05 s).
        refine: False skips the back-end's refinement (integrated front-end only; an ablation).
        trajectory_rate_hz: rate of the returned trajectory's samples.
        max_events: refuse scenes with more events (the event budget).
        time_budget_s: raise when the run has used more CPU seconds (the time budget; nothing is kept).
        iwe_percentile: (``cmax-slam``) percentile of the panoramic IWE's non-zero pixels mapped to white.
    """

    events_per_pixel: float = 0.5
    packet_dt_s: float = 0.01
    batch: int = 100
    frontend_sigma: float = 1.0
    frontend_max_iter: int = 50
    max_span_factor: float = 10.0
    frontend_margin: int = -1
    spline_degree: int = 1
    dt_knot: float = 0.05
    window_s: float = 0.2
    stride_s: float = 0.1
    backend_pano_height: int = 0
    backend_sigma: float = 1.0
    backend_sample: int = 1
    backend_max_iter: int = 50
    min_event_rate: float = 10_000.0
    max_update_times: int = 200
    refine: bool = True
    trajectory_rate_hz: float = 1000.0
    max_events: int = 40_000_000
    time_budget_s: float = 290.0
    iwe_percentile: float = 99.0

    def __post_init__(self) -> None:
        pos = {"events_per_pixel": self.events_per_pixel, "packet_dt_s": self.packet_dt_s, "dt_knot": self.dt_knot,
               "window_s": self.window_s, "stride_s": self.stride_s, "trajectory_rate_hz": self.trajectory_rate_hz,
               "time_budget_s": self.time_budget_s, "max_span_factor": self.max_span_factor}
        for k, v in pos.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise PanoScanError(f"cmax-slam: {k} must be a positive number, got {v!r}")
        for k in ("batch", "frontend_max_iter", "backend_sample", "backend_max_iter", "max_events"):
            if int(getattr(self, k)) < 1:
                raise PanoScanError(f"cmax-slam: {k} must be >= 1, got {getattr(self, k)!r}")
        if self.frontend_margin < -1:
            raise PanoScanError(f"cmax-slam: frontend_margin must be -1 (auto) or >= 0, got {self.frontend_margin!r}")
        if self.spline_degree not in (1, 3):
            raise PanoScanError(f"cmax-slam: spline_degree must be 1 or 3, got {self.spline_degree!r}")
        if self.stride_s > self.window_s:
            raise PanoScanError(f"cmax-slam: stride_s ({self.stride_s}) must be <= window_s ({self.window_s})")
        if self.backend_pano_height < 0 or self.backend_pano_height % 2 and self.backend_pano_height:
            raise PanoScanError(f"cmax-slam: backend_pano_height must be 0 (auto) or a positive even number, "
                                f"got {self.backend_pano_height}")
        if self.frontend_sigma < 0 or self.backend_sigma < 0:
            raise PanoScanError(f"cmax-slam: blur sigmas must be >= 0, got {self.frontend_sigma}, {self.backend_sigma}")
        if not 0 < self.iwe_percentile <= 100:
            raise PanoScanError(f"cmax-slam: iwe_percentile must be in (0, 100], got {self.iwe_percentile}")


@dataclass(frozen=True)
class CMaxSLAMSMTConfig(CMaxSLAMConfig):
    """CMax-SLAM's trajectory plus SMT's mapping (the EKF and display parameters added).

    Attributes:
        contrast: the nominal contrast threshold C (a scene's own thresholds are hidden).
        prior_var: prior variance of each gradient component (log intensity per panorama pixel, squared).
        rel_noise: relative measurement noise of ``C / tau``.
        abs_noise: absolute measurement noise floor (1/s).
        tau_min_s, tau_max_s: clip of the time since a pixel's previous event (s).
        converged: a pixel is valid when its covariance's smallest eigenvalue is below this share of the prior.
        min_hits: and it had at least this many measurements.
        mask_radius: the mask is the converged pixels dilated by this many pixels, within the estimated
            scan's coverage (0: the converged pixels only). The EKF is event-driven: a flat region fires no
            events, so it never converges though the sensor saw it; the Poisson solve fills it from its
            converged borders, and the radius says how far that fill is trusted.
        map_height: the mapping panorama's height (0: the output's); the result is resampled to the output.
        display: ``srgb`` or ``stretch`` (:func:`.smt.display_luma`).
        white_percentile: percentile of L on the mask shown as white.
    """

    contrast: float = 0.2
    prior_var: float = 1.0
    rel_noise: float = 0.5
    abs_noise: float = 1.0
    tau_min_s: float = 5e-4
    tau_max_s: float = 0.5
    converged: float = 0.25
    min_hits: int = 3
    mask_radius: int = 3
    map_height: int = 0
    display: str = "srgb"
    white_percentile: float = 99.0

    def __post_init__(self) -> None:
        super().__post_init__()
        from baselines.cmax_slam.smt import DISPLAYS

        for k in ("contrast", "prior_var", "rel_noise", "tau_min_s", "tau_max_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise PanoScanError(f"cmax-slam-smt: {k} must be > 0, got {v!r}")
        if self.abs_noise < 0 or self.tau_max_s < self.tau_min_s:
            raise PanoScanError(f"cmax-slam-smt: need abs_noise >= 0 and tau_max_s >= tau_min_s, got "
                                f"{self.abs_noise}, {self.tau_min_s}, {self.tau_max_s}")
        if self.mask_radius < 0:
            raise PanoScanError(f"cmax-slam-smt: mask_radius must be >= 0, got {self.mask_radius!r}")
        if not 0 < self.converged <= 1:
            raise PanoScanError(f"cmax-slam-smt: converged must be in (0, 1], got {self.converged}")
        if self.display not in DISPLAYS:
            raise PanoScanError(f"cmax-slam-smt: display must be one of {', '.join(DISPLAYS)}, got {self.display!r}")
        if not 0 < self.white_percentile <= 100:
            raise PanoScanError(f"cmax-slam-smt: white_percentile must be in (0, 100], got {self.white_percentile}")
        if self.map_height < 0 or self.map_height % 2:
            raise PanoScanError(f"cmax-slam-smt: map_height must be 0 (the output's) or even, got {self.map_height}")


#: ``stage(name)`` -> a context manager timing that stage (:meth:`benchmark.api.Method.stage`).
StageFn = Callable[[str], contextlib.AbstractContextManager[None]]


def _no_stage(name: str) -> contextlib.AbstractContextManager[None]:
    return contextlib.nullcontext()


def track(t_us: np.ndarray, bearings: np.ndarray, camera: Any, cfg: CMaxSLAMConfig, *,
          stage: StageFn | None = None, deadline: float | None = None) -> dict[str, Any]:
    """CMax-SLAM's tracking: the front-end's angular velocities, the back-end's spline, its sampled trajectory.

    The one pipeline behind both plugins and :func:`estimate`; it never reads ground-truth poses.

    Args:
        t_us: [N] int64 event times (sorted).
        bearings: [N, 3] the events' undistorted camera-frame bearings.
        camera: the calibration (:class:`panoscan.geometry.Camera`).
        cfg: the settings.
        stage: times the ``front_end`` and ``back_end`` stages (None: untimed).
        deadline: ``time.process_time()`` value after which a :class:`PanoScanError` is raised.

    Returns:
        ``backend`` (:class:`.backend.BackEndResult`), ``trajectory`` ``(t_us, q)`` (first pose the identity,
        sampled at ``cfg.trajectory_rate_hz``), ``frontend`` (:class:`.frontend.FrontEndResult`) and ``extra``
        (diagnostics for the result file).
    """
    from baselines.cmax_slam.backend import run_backend
    from baselines.cmax_slam.frontend import run_frontend

    stage = stage or _no_stage
    h, w = camera.height, camera.width
    n_packet = packet_size(w, h, cfg.events_per_pixel)
    max_span = still_span_s(n_packet, len(t_us), float(t_us[-1] - t_us[0]) * 1e-6, cfg.packet_dt_s,
                            cfg.max_span_factor)
    still_rate = n_packet / max_span
    margin = frontend_margin(w, h, cfg.frontend_margin)
    with stage("front_end"):
        fe = run_frontend(t_us, bearings, np.asarray(camera.K), (h, w), n_events=n_packet, dt_s=cfg.packet_dt_s,
                          batch=cfg.batch, sigma=cfg.frontend_sigma, max_iter=cfg.frontend_max_iter,
                          max_span_factor=max_span / cfg.packet_dt_s, margin=margin, deadline=deadline)
    hb = backend_height(float(camera.K[0, 0]), cfg.backend_pano_height)
    with stage("back_end"):
        fp = np.ascontiguousarray(camera.bearings()[::2, ::2].reshape(-1, 3))
        be = run_backend(t_us, bearings, fe.t_us, fe.omega, fp, (hb, 2 * hb), dt_knot=cfg.dt_knot,
                         degree=cfg.spline_degree, window_s=cfg.window_s, stride_s=cfg.stride_s,
                         batch=cfg.batch, sigma=cfg.backend_sigma, sample=cfg.backend_sample,
                         max_iter=cfg.backend_max_iter, min_rate=cfg.min_event_rate,
                         max_update_times=cfg.max_update_times, refine=cfg.refine,
                         still_rate=still_rate, deadline=deadline)
        traj = sample_trajectory(be, int(t_us[0]), int(t_us[-1]), cfg.trajectory_rate_hz)
    extra = {"events": int(len(t_us)), "packet_events": n_packet, "still_span_s": max_span,
             "still_rate": still_rate, "frontend_margin": margin, "packets": int(len(fe.t_us)),
             "still_packets": int(fe.still.sum()), "frontend_evals": int(fe.n_evals),
             "frontend_events_warped": int(fe.events_warped), "backend_pano_height": hb,
             "windows": be.windows, "windows_refined": be.windows_refined, "backend_evals": be.n_evals}
    return {"frontend": fe, "backend": be, "trajectory": traj, "extra": extra}


def _estimate_config(config: CMaxSLAMConfig | dict | None) -> CMaxSLAMConfig:
    if config is None:
        return CMaxSLAMConfig()
    if isinstance(config, CMaxSLAMConfig):
        return config
    if isinstance(config, dict):
        from panoscan.config import from_dict

        return from_dict(CMaxSLAMConfig, config)
    raise PanoScanError(f"cmax-slam: config must be a CMaxSLAMConfig, a dict or None, got {type(config).__name__}")


def _check_events(ev: np.ndarray, camera: Any, cfg: CMaxSLAMConfig) -> None:
    names = getattr(ev.dtype, "names", None) or ()
    if not {"x", "y", "t"} <= set(names):
        raise PanoScanError(f"cmax-slam: events need fields x, y, t (structured array), got {names or ev.dtype}")
    n = len(ev)
    if n > cfg.max_events:
        raise PanoScanError(f"cmax-slam: {n} events, over the event budget max_events={cfg.max_events}")
    if n < 2 * cfg.batch:
        raise PanoScanError(f"cmax-slam: {n} events, too few to track (at least 2 * batch = {2 * cfg.batch})")
    x_max, y_max = int(ev["x"].max()), int(ev["y"].max())
    if x_max >= camera.width or y_max >= camera.height or int(ev["x"].min()) < 0 or int(ev["y"].min()) < 0:
        raise PanoScanError(f"cmax-slam: event coordinates reach x {x_max}, y {y_max}: outside the "
                            f"{camera.width} x {camera.height} sensor")
    t = np.asarray(ev["t"])
    if np.any(np.diff(t) < 0):
        raise PanoScanError("cmax-slam: event times must be sorted (non-decreasing)")
    if int(t[-1]) <= int(t[0]):
        raise PanoScanError(f"cmax-slam: the events span no time (all at t = {int(t[0])} us)")


def estimate(scene_or_events: Any, camera: Any = None, config: CMaxSLAMConfig | dict | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """The CMax-SLAM trajectory ``(t_us, q)`` of a scene or of events and their camera (front-end + back-end).

    The signature of :func:`baselines.es_icp.estimate` (EPBA / EMBA's ``front_end``): ``t_us`` int64 [N]
    strictly increasing (every ``1 / trajectory_rate_hz`` from the first event to the last), ``q`` float64
    [N, 4] (w, x, y, z) camera-to-world, ``q[0]`` the identity (the method's own world frame: compare with
    a reference only after a gauge alignment). Ground-truth poses are never read.

    Args:
        scene_or_events: a scene (anything with ``camera`` and ``events()``: a :class:`benchmark.api.Scene`
            or :class:`panoscan.format.Scene`) or a structured event array (fields x, y, t [us], sorted by t).
        camera: the calibration; required with an event array, overrides the scene's when given.
        config: a :class:`CMaxSLAMConfig`, a dict of its fields, or None (the defaults); its ``max_events``
            and ``time_budget_s`` (CPU seconds) apply.

    Raises:
        PanoScanError: no camera for an event array, malformed, unsorted or out-of-sensor events, too few or
            too many events, events spanning no time, a bad config, or the time budget exceeded.
    """
    cfg = _estimate_config(config)
    deadline = time.process_time() + cfg.time_budget_s
    is_scene = hasattr(scene_or_events, "events") and hasattr(scene_or_events, "camera")
    if camera is None:
        if not is_scene:
            raise PanoScanError("cmax-slam: an event array needs its camera (camera=Camera(...))")
        camera = scene_or_events.camera
    ev = scene_or_events.events() if is_scene else np.asarray(scene_or_events)
    _check_events(ev, camera, cfg)
    t_us, b = _event_inputs(ev, camera)
    return track(t_us, b, camera, cfg, deadline=deadline)["trajectory"]


def _event_inputs(ev: np.ndarray, camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`track` takes of an event array: int64 times [N] and undistorted bearings [N, 3]."""
    b = np.ascontiguousarray(camera.bearings()[ev["y"], ev["x"]], dtype=np.float64)
    return np.asarray(ev["t"], dtype=np.int64), b


class _Tracker:
    """What both plugins share: the budgets, the events' loading and :func:`track`."""

    def __init__(self, method: Method, cfg: CMaxSLAMConfig, scene: Scene) -> None:
        self.method, self.cfg, self.scene = method, cfg, scene
        self.deadline = time.process_time() + cfg.time_budget_s
        n = scene.num_events
        if n > cfg.max_events:
            raise PanoScanError(f"{method.display_name}: scene {scene.scene_id!r} has {n} events, over the event "
                                f"budget max_events={cfg.max_events} (raise it with --method-arg max_events=N)")
        if n < 2 * cfg.batch:
            raise PanoScanError(f"{method.display_name}: scene {scene.scene_id!r} has {n} events, too few to track")

    def check_time(self, where: str) -> None:
        if time.process_time() > self.deadline:
            raise PanoScanError(f"{self.method.display_name}: time budget time_budget_s={self.cfg.time_budget_s} "
                                f"exceeded ({where})")

    def run(self) -> dict[str, Any]:
        m, scene = self.method, self.scene
        with m.stage("load"):
            ev = scene.events()
            cam = scene.camera
            t_us, b = _event_inputs(ev, cam)
        self.check_time("load")
        out = track(t_us, b, cam, self.cfg, stage=m.stage, deadline=self.deadline)
        self.check_time("back-end")
        return {"t_us": t_us, "bearings": b, "camera": cam, "ev": ev, **out}


def sample_trajectory(be: Any, t0_us: int, t1_us: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The back-end's spline sampled at ``rate_hz`` over ``[t0_us, t1_us]``, re-gauged to start at identity."""
    from panoscan.geometry import quat_conjugate, quat_multiply, quat_normalize

    step = max(1, int(round(1e6 / rate_hz)))
    t = np.arange(t0_us, t1_us + 1, step, dtype=np.int64)
    if t[-1] != t1_us:
        t = np.append(t, np.int64(t1_us))
    q = be.rotations(t * 1e-6)
    q = quat_normalize(quat_multiply(quat_conjugate(q[:1]), q))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    return t, q


def _batched_rotations(be: Any, t_us: np.ndarray, batch: int, gauge: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per mini-batch: (batch index of each event, rotation matrices [B, 3, 3], world angular velocity [B, 3])."""
    from panoscan.geometry import quat_conjugate, quat_multiply, quat_to_matrix, quat_to_rotvec

    n = len(t_us)
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    mid = 0.5 * (t_us[starts] + t_us[ends]).astype(np.float64) * 1e-6
    batch_of = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, n)))
    g = quat_conjugate(gauge)[None]
    q = quat_multiply(g, be.rotations(mid))
    h = 5e-4
    qa = quat_multiply(g, be.rotations(mid + h))
    qb = quat_multiply(g, be.rotations(mid - h))
    omega_w = quat_to_rotvec(quat_multiply(qa, quat_conjugate(qb))) / (2 * h)
    return batch_of, quat_to_matrix(q), omega_w


def support_mask(converged: np.ndarray, camera: Any, q: np.ndarray, radius: int) -> np.ndarray:
    """Converged pixels dilated by ``radius`` (disc, wrapping in longitude), kept inside the scan's coverage."""
    from scipy.ndimage import binary_dilation

    H, W = converged.shape
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    disc = xx ** 2 + yy ** 2 <= radius ** 2
    padded = np.concatenate([converged[:, -radius:], converged, converged[:, :radius]], axis=1)
    grown = binary_dilation(padded, structure=disc)[:, radius:radius + W]
    return grown & _coverage(camera, q, H, W)


def _coverage(camera: Any, q: np.ndarray, H: int, W: int) -> np.ndarray:
    """The panorama pixels (bool H x W) the trajectory ``q`` (at most ~2000 of its poses) lets the camera see."""
    from panoscan.geometry import coverage_mask, quat_to_matrix

    return coverage_mask(camera, quat_to_matrix(q[:: max(1, len(q) // 2000)]), H, W).astype(bool)


class CMaxSLAM(Method):
    """CMax-SLAM: front-end angular velocities + back-end spline refinement; the image is its panoramic IWE."""

    name = "cmax-slam"
    cost = "slow"
    requires = ()
    uses_gt_poses = False
    Config = CMaxSLAMConfig
    version = "3"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Track the rotation and draw the events on the panorama with it."""
        from baselines.cmax_slam import kernels
        from benchmark.images import normalise_event_map

        cfg = self.config
        tr = _Tracker(self, cfg, scene)
        out = tr.run()
        H, W = scene.pano_shape
        t_us, q = out["trajectory"]
        with self.stage("mapping"):
            gauge = out["backend"].rotations(np.array([t_us[0] * 1e-6]))[0]
            batch_of, R, _ = _batched_rotations(out["backend"], out["t_us"], cfg.batch, gauge)
            emap = np.zeros((H, W))
            for a in range(0, len(batch_of), 1_000_000):
                sl = slice(a, a + 1_000_000)
                d = np.einsum("nij,nj->ni", R[batch_of[sl]], out["bearings"][sl])
                emap += kernels.pano_vote_full(d, H, W)
            luma = normalise_event_map(emap.astype(np.float32), cfg.iwe_percentile)
            mask = _coverage(out["camera"], q, H, W)
        return Reconstruction(luma=luma, mask=mask, trajectory=(t_us, q), extra=out["extra"])


class CMaxSLAMSMT(Method):
    """CMax-SLAM's trajectory + SMT mapping: per-pixel gradient EKF and Poisson integration (the paper's row)."""

    name = "cmax-slam-smt"
    cost = "slow"
    requires = ()
    uses_gt_poses = False
    Config = CMaxSLAMSMTConfig
    version = "3"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Track the rotation, then map the panorama's log-intensity gradient and integrate it."""
        from baselines.cmax_slam import kernels, smt

        cfg = self.config
        tr = _Tracker(self, cfg, scene)
        out = tr.run()
        H, W = scene.pano_shape
        Hm = cfg.map_height or H
        Wm = 2 * Hm
        t_us, q = out["trajectory"]
        ev, cam = out["ev"], out["camera"]
        with self.stage("mapping"):
            gauge = out["backend"].rotations(np.array([t_us[0] * 1e-6]))[0]
            batch_of, R, omega_w = _batched_rotations(out["backend"], out["t_us"], cfg.batch, gauge)
            n = len(batch_of)
            u = np.empty(n, np.float32)
            v = np.empty(n, np.float32)
            pu = np.empty(n, np.float32)
            pv = np.empty(n, np.float32)
            for a in range(0, n, 1_000_000):
                sl = slice(a, a + 1_000_000)
                d = np.einsum("nij,nj->ni", R[batch_of[sl]], out["bearings"][sl])
                u[sl], v[sl], pu[sl], pv[sl] = smt.pixel_velocity(d, omega_w[batch_of[sl]], Hm, Wm)
            tr.check_time("mapping")
            pix = ev["y"].astype(np.int64) * cam.width + ev["x"].astype(np.int64)
            t_s = (out["t_us"] - out["t_us"][0]) * 1e-6
            g, P, hits, used = kernels.ekf_gradient_map(
                pix, t_s, ev["p"].astype(np.float64), u, v, pu, pv, cam.width * cam.height, Hm, Wm,
                float(cfg.contrast), float(cfg.prior_var), float(cfg.rel_noise), float(cfg.abs_noise),
                float(cfg.tau_min_s), float(cfg.tau_max_s))
            tr_p = P[..., 0] + P[..., 2]
            det = P[..., 0] * P[..., 2] - P[..., 1] ** 2
            lam_min = 0.5 * (tr_p - np.sqrt(np.maximum(tr_p ** 2 - 4 * det, 0.0)))
            mask_m = (lam_min < cfg.converged * cfg.prior_var) & (hits >= cfg.min_hits)
            if cfg.mask_radius:
                mask_m = support_mask(mask_m, cam, q, cfg.mask_radius)
        tr.check_time("mapping")
        with self.stage("integration"):
            gu, gv = smt.centred_to_forward(g)
            L = smt.poisson_periodic(gu, gv)
            if Hm != H:
                from scipy.ndimage import zoom

                L = zoom(L, (H / Hm, W / Wm), order=1, mode="grid-wrap")
                mask_m = zoom(mask_m.astype(np.float64), (H / Hm, W / Wm), order=1) > 0.5
            if not mask_m.any():
                raise PanoScanError(f"cmax-slam-smt: no panorama pixel converged on scene {scene.scene_id!r}")
            luma = smt.display_luma(L, mask_m, cfg.display, cfg.white_percentile)
        extra = dict(out["extra"], ekf_updates=int(used[0]), mask_fraction=float(mask_m.mean()))
        return Reconstruction(luma=luma, mask=mask_m, trajectory=(t_us, q), extra=extra)
