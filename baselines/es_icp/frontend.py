"""The ES-ICP front-end: events in, one rotation per event frame out (see the package docstring).

The frame loop runs in numba (:func:`_track`) and returns to Python only at a keyframe, where the frame's
points enter the map through regional density control and the local k-d tree is rebuilt
(:class:`SphereMap`). The map keeps every accepted point (capped per cell); the tree holds those within the
camera's half-diagonal field of view plus a margin of the keyframe's optical axis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

from baselines.es_icp.config import EsIcpConfig
from baselines.es_icp.core import _exp_into, _icp, density_capacity, density_filter, select_cap
from baselines.es_icp.kdtree import KDTree, build_kdtree
from panoscan.errors import PanoScanError

__all__ = ["SphereMap", "EsIcpResult", "run", "estimate", "camera_radius"]


def camera_radius(camera: Any) -> float:
    """Largest angle (rad) between the optical axis and a pixel-centre bearing of the camera."""
    b = camera.bearings().reshape(-1, 3)
    return float(np.arccos(np.clip(b[:, 2].min(), -1.0, 1.0)))


class SphereMap:
    """The spherical map: unit points (world frame) under regional density control, and its local k-d tree.

    Args:
        config: cell size and capacities, tree leaf size.
        view_radius_rad: the tree holds the points within this angle of the axis it was built about.
    """

    def __init__(self, config: EsIcpConfig, view_radius_rad: float) -> None:
        self.config = config
        self.radius = float(view_radius_rad)
        self.capacity = density_capacity(config.cell_deg, config.cell_capacity, config.min_cell_capacity)
        self.counts = np.zeros((len(self.capacity), int(round(360.0 / config.cell_deg))), np.int64)
        self._pts = np.empty((4096, 3))
        self.n = 0
        self.tree: KDTree = build_kdtree(np.empty((0, 3)), config.leaf_size)
        self.rebuilds = 0
        self.rebuild_s = 0.0
        self.tree_sizes: list[int] = []

    @property
    def points(self) -> np.ndarray:
        """A read-only view of the map's points ``[n, 3]``."""
        v = self._pts[:self.n]
        v.flags.writeable = False
        return v

    def add(self, points: np.ndarray) -> int:
        """Add the points density control accepts; returns how many it took."""
        keep, self.counts = density_filter(points, self.counts, self.capacity, self.config.cell_deg)
        new = np.asarray(points, dtype=np.float64)[keep]
        if self.n + len(new) > len(self._pts):
            grown = np.empty((max(2 * len(self._pts), self.n + len(new)), 3))
            grown[:self.n] = self._pts[:self.n]
            self._pts = grown
        self._pts[self.n:self.n + len(new)] = new
        self.n += len(new)
        return int(len(new))

    def rebuild(self, axis: np.ndarray) -> KDTree:
        """Rebuild the tree over the map points within the view radius of ``axis`` (unit, world frame)."""
        t0 = time.perf_counter()
        sel = select_cap(self._pts[:self.n], axis, self.radius)
        self.tree = build_kdtree(self._pts[sel], self.config.leaf_size)
        self.rebuilds += 1
        self.rebuild_s += time.perf_counter() - t0
        self.tree_sizes.append(self.tree.n)
        return self.tree


@dataclass
class EsIcpResult:
    """What :func:`run` returns: the trajectory and per-frame diagnostics.

    Attributes:
        t_us: ``[F]`` int64 frame times (mid time of each frame's events), strictly increasing.
        q: ``[F, 4]`` camera-to-world quaternions (w, x, y, z); the first is the identity.
        inliers: ``[F]`` ICP inliers per frame (the first frame: 0).
        iterations: ``[F]`` Gauss-Newton iterations per frame.
        associations: ``[F]`` neighbour searches per frame.
        failed: ``[F]`` bool, frames that kept the guess (too few inliers).
        keyframe: ``[F]`` bool, frames added to the map.
        stats: totals and timings (JSON-able).
    """

    t_us: np.ndarray
    q: np.ndarray
    inliers: np.ndarray
    iterations: np.ndarray
    associations: np.ndarray
    failed: np.ndarray
    keyframe: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``(t_us, q)``."""
        return self.t_us, self.q


# ------------------------------------------------------------------------------------------ frame loop
@numba.njit(cache=True, nogil=True)
def _rel_angle(A: np.ndarray, B: np.ndarray) -> float:  # pragma: no cover - compiled
    """Angle of ``A^T B``."""
    tr = 0.0
    for r in range(3):
        for c in range(3):
            tr += A[r, c] * B[r, c]
    return math.acos(min(1.0, max(-1.0, 0.5 * (tr - 1.0))))


@numba.njit(cache=True, nogil=True)
def _log_rel(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Rotation vector of ``A^T B`` (small to moderate angles) into ``out``."""
    M = A.T @ B
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    ang = math.acos(min(1.0, max(-1.0, 0.5 * (tr - 1.0))))
    s = 0.5 if ang < 1e-7 else 0.5 * ang / math.sin(ang)
    out[0] = s * (M[2, 1] - M[1, 2])
    out[1] = s * (M[0, 2] - M[2, 0])
    out[2] = s * (M[1, 0] - M[0, 1])


@numba.njit(cache=True, nogil=True)
def _track(xs: np.ndarray, ys: np.ndarray, ts: np.ndarray, starts: np.ndarray, f0: int, table: np.ndarray,
           width: int, R_out: np.ndarray, t_out: np.ndarray, inl_out: np.ndarray, it_out: np.ndarray,
           as_out: np.ndarray, st_out: np.ndarray, R_kf: np.ndarray, omega: np.ndarray, have_omega: bool,
           kf_rad: float, mc: bool, cv: bool, k: int, max_iter: int, eps: float, min_inliers: int,
           line_tol2: float, res_tol2: float, reassoc: float, nb_r2: float, b_kf: np.ndarray,
           pts: np.ndarray, node_lo: np.ndarray, node_hi: np.ndarray, node_dim: np.ndarray,
           node_split: np.ndarray, node_left: np.ndarray, node_right: np.ndarray):  # pragma: no cover
    """Track frames ``f0, f0 + 1, ...`` until one becomes a keyframe or the frames run out.

    ``f0 >= 1``: frame ``f0 - 1`` is done. A keyframe's compensated bearings go to ``b_kf``. Returns ``(next frame, keyframe?, n_kf,
    have_omega)``; ``omega`` is updated in place.
    """
    n_frames = starts.shape[0] - 1
    E = np.empty((3, 3))
    Rg = np.empty((3, 3))
    w = np.empty(3)
    f = f0
    while f < n_frames:
        s, e = starts[f], starts[f + 1]
        m = e - s
        t_mid = 0.5 * (float(ts[s]) + float(ts[e - 1]))
        t_out[f] = t_mid
        dt_pred = (t_mid - t_out[f - 1]) * 1e-6
        b = np.empty((m, 3))
        use = have_omega and mc
        for i in range(m):
            p = ys[s + i] * width + xs[s + i]
            bx, by, bz = table[p, 0], table[p, 1], table[p, 2]
            if use:
                dt = (float(ts[s + i]) - t_mid) * 1e-6
                _exp_into(omega[0] * dt, omega[1] * dt, omega[2] * dt, E)
                b[i, 0] = E[0, 0] * bx + E[0, 1] * by + E[0, 2] * bz
                b[i, 1] = E[1, 0] * bx + E[1, 1] * by + E[1, 2] * bz
                b[i, 2] = E[2, 0] * bx + E[2, 1] * by + E[2, 2] * bz
            else:
                b[i, 0], b[i, 1], b[i, 2] = bx, by, bz
        R_last = R_out[f - 1]
        if have_omega and cv:
            _exp_into(omega[0] * dt_pred, omega[1] * dt_pred, omega[2] * dt_pred, E)
            Rg[:, :] = R_last @ E
        else:
            Rg[:, :] = R_last
        R, n_inl, iters, n_assoc, status = _icp(b, Rg, k, max_iter, eps, min_inliers, line_tol2, res_tol2,
                                                reassoc, nb_r2, pts, node_lo, node_hi, node_dim, node_split,
                                                node_left, node_right)
        R_out[f] = R
        inl_out[f] = n_inl
        it_out[f] = iters
        as_out[f] = n_assoc
        st_out[f] = status
        if dt_pred > 0:
            _log_rel(R_last, R, w)
            omega[0], omega[1], omega[2] = w[0] / dt_pred, w[1] / dt_pred, w[2] / dt_pred
            have_omega = True
        f += 1
        if status == 0 and _rel_angle(R_kf, R) > kf_rad:
            b_kf[:m] = b
            return f, True, m, have_omega
    return f, False, 0, have_omega


# ------------------------------------------------------------------------------------------- inputs
def _is_scene(obj: Any) -> bool:
    return hasattr(obj, "iter_events") and hasattr(obj, "camera")


def _event_chunks(source: Any, chunk: int) -> Iterator[np.ndarray]:
    if _is_scene(source):
        yield from source.iter_events(chunk)
        return
    ev = np.asarray(source)
    for s in range(0, len(ev), chunk):
        yield ev[s:s + chunk]


def _check_events(ev: np.ndarray, camera: Any, t_last: int | None) -> None:
    names = getattr(ev.dtype, "names", None) or ()
    if not {"x", "y", "t"} <= set(names):
        raise PanoScanError(f"es-icp: events need fields x, y, t (structured array), got {names or ev.dtype}")
    if not len(ev):
        return
    x_max, y_max = int(ev["x"].max()), int(ev["y"].max())
    if x_max >= camera.width or y_max >= camera.height or int(ev["x"].min()) < 0 or int(ev["y"].min()) < 0:
        raise PanoScanError(f"es-icp: event coordinates reach x {x_max}, y {y_max}: outside the "
                            f"{camera.width} x {camera.height} sensor")
    t = ev["t"]
    if np.any(np.diff(t) < 0) or (t_last is not None and int(t[0]) < t_last):
        raise PanoScanError("es-icp: event times must be sorted (non-decreasing)")


# ---------------------------------------------------------------------------------------------- run
def run(scene_or_events: Any, camera: Any = None, config: EsIcpConfig | dict | None = None) -> EsIcpResult:
    """Track the rotation of a scan with ES-ICP; the trajectory and diagnostics.

    Args:
        scene_or_events: a scene (anything with ``camera`` and ``iter_events(chunk)``: a
            :class:`benchmark.api.Scene` or :class:`panoscan.format.Scene`) or a structured event array
            (fields x, y, t [us] and p, sorted by t).
        camera: the calibration (:class:`panoscan.geometry.Camera`); required with an event array,
            overrides the scene's when given.
        config: an :class:`EsIcpConfig`, a dict of its fields, or None for the defaults.

    Raises:
        PanoScanError: no camera for an event array, malformed or unsorted events, coordinates outside the
            sensor, fewer events than one frame, or a bad config.
    """
    cfg = _config(config)
    if camera is None:
        if not _is_scene(scene_or_events):
            raise PanoScanError("es-icp: an event array needs its camera (camera=Camera(...))")
        camera = scene_or_events.camera
    wall0 = time.perf_counter()
    table = np.ascontiguousarray(camera.bearings().reshape(-1, 3))
    smap = SphereMap(cfg, camera_radius(camera) + math.radians(cfg.local_margin_deg))
    fe = cfg.frame_events
    kf_rad, line2 = math.radians(cfg.keyframe_deg), math.radians(cfg.line_tol_deg) ** 2
    res2, reassoc = math.radians(cfg.residual_tol_deg) ** 2, math.radians(cfg.reassociate_deg)
    nb2 = math.radians(cfg.neighbour_radius_deg) ** 2
    cpu0 = time.process_time()
    track_cpu = 0.0

    R_parts: list[np.ndarray] = []
    t_parts: list[np.ndarray] = []
    diag_parts: list[tuple[np.ndarray, ...]] = []
    kf_frames: list[int] = []
    R_kf = np.eye(3)
    omega = np.zeros(3)
    have_omega = False
    R_prev = None  # the last pose of the previous batch
    t_prev = 0.0
    n_done = 0  # frames finished in earlier batches
    carry = np.zeros(0, dtype=[("x", "<u2"), ("y", "<u2"), ("t", "<i8")])
    t_last_ev: int | None = None
    track_s = 0.0
    n_events = 0
    b_kf = np.empty((fe, 3))
    chunks = _event_chunks(scene_or_events, cfg.chunk)
    exhausted = False
    while not exhausted:
        ev = next(chunks, None)
        if ev is None:
            exhausted = True
            ev = carry[:0]
        else:
            _check_events(ev, camera, t_last_ev)
            if len(ev):
                t_last_ev = int(ev["t"][-1])
            n_events += len(ev)
        xs = np.concatenate([carry["x"], ev["x"].astype("<u2", copy=False)]).astype(np.int64)
        ys = np.concatenate([carry["y"], ev["y"].astype("<u2", copy=False)]).astype(np.int64)
        ts = np.concatenate([carry["t"], ev["t"].astype("<i8", copy=False)])
        n_full = len(xs) // fe
        if exhausted:
            rest = len(xs) - n_full * fe
            starts = np.arange(n_full + 1, dtype=np.int64) * fe
            if rest >= min(cfg.min_frame_events, fe):
                starts = np.append(starts, len(xs))
            used = len(xs)
        else:
            starts = np.arange(n_full + 1, dtype=np.int64) * fe
            used = n_full * fe
        carry = np.zeros(len(xs) - used, dtype=carry.dtype)
        carry["x"], carry["y"], carry["t"] = xs[used:], ys[used:], ts[used:]
        n_frames = len(starts) - 1
        if n_frames <= 0:
            continue
        # one leading slot holds the last pose of the previous batch (frame f0 - 1 of _track)
        R_out = np.empty((n_frames + 1, 3, 3))
        t_out = np.empty(n_frames + 1)
        inl = np.zeros(n_frames + 1, np.int64)
        its = np.zeros(n_frames + 1, np.int64)
        ass = np.zeros(n_frames + 1, np.int64)
        sts = np.zeros(n_frames + 1, np.int64)
        st = np.concatenate([[0], starts])  # frame j of this batch is slot j + 1
        f = 1
        if R_prev is None:  # the very first frame: the world frame, and the first map
            s0, e0 = starts[0], starts[1]
            R_out[1] = np.eye(3)
            t_out[1] = 0.5 * (float(ts[s0]) + float(ts[e0 - 1]))
            smap.add(table[ys[s0:e0] * camera.width + xs[s0:e0]])
            smap.rebuild(np.array([0.0, 0.0, 1.0]))
            kf_frames.append(0)
            f = 2
            R_out[0] = np.eye(3)
            t_out[0] = t_out[1] - 1.0
        else:
            R_out[0] = R_prev
            t_out[0] = t_prev
        while f <= n_frames:
            t0, c0 = time.perf_counter(), time.process_time()
            f, is_kf, m, have_omega = _track(xs, ys, ts, st, f, table, camera.width, R_out, t_out, inl, its, ass,
                                             sts, R_kf, omega, have_omega, kf_rad, cfg.motion_compensation,
                                             cfg.constant_velocity, cfg.neighbours, cfg.max_iterations, cfg.eps,
                                             cfg.min_inliers, line2, res2, reassoc, nb2, b_kf, *smap.tree)
            track_s += time.perf_counter() - t0
            track_cpu += time.process_time() - c0
            if is_kf:
                R = R_out[f - 1]
                R_kf = R.copy()
                smap.add(b_kf[:m] @ R.T)
                smap.rebuild(R[:, 2])
                kf_frames.append(n_done + f - 2)
        R_parts.append(R_out[1:])
        t_parts.append(t_out[1:])
        diag_parts.append((inl[1:], its[1:], ass[1:], sts[1:]))
        R_prev, t_prev = R_out[-1].copy(), float(t_out[-1])
        n_done += n_frames
    if n_done == 0:
        raise PanoScanError(f"es-icp: {n_events} events: fewer than one frame of "
                            f"{min(cfg.min_frame_events, fe)} events")
    return _result(R_parts, t_parts, diag_parts, kf_frames, smap, cfg, n_events, track_s, track_cpu,
                   time.perf_counter() - wall0, time.process_time() - cpu0)


def _result(R_parts: list[np.ndarray], t_parts: list[np.ndarray], diag_parts: list[tuple[np.ndarray, ...]],
            kf_frames: list[int], smap: SphereMap, cfg: EsIcpConfig, n_events: int, track_s: float,
            track_cpu_s: float, wall_s: float, cpu_s: float) -> EsIcpResult:
    from panoscan.geometry import matrix_to_quat, quat_normalize

    R = np.concatenate(R_parts)
    t = np.rint(np.concatenate(t_parts)).astype(np.int64)
    # frames whose mid times round to the same microsecond: keep times strictly increasing
    t = np.maximum.accumulate(t - np.arange(len(t))) + np.arange(len(t))
    q = quat_normalize(matrix_to_quat(R))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    q = np.where(q[:, :1] < 0, -q, q)
    inl, its, ass, sts = (np.concatenate(c) for c in zip(*diag_parts, strict=True))
    failed = sts != 0
    failed[0] = False
    kf = np.zeros(len(t), bool)
    kf[np.asarray(kf_frames, dtype=np.int64)] = True
    n = len(t)
    stats = {"frames": int(n), "events": int(n_events), "failed_frames": int(failed.sum()),
             "keyframes": int(kf.sum()), "map_points": int(smap.n), "tree_rebuilds": int(smap.rebuilds),
             "tree_points_mean": float(np.mean(smap.tree_sizes)) if smap.tree_sizes else 0.0,
             "tree_points_max": int(max(smap.tree_sizes)) if smap.tree_sizes else 0,
             "mean_inliers": float(inl[1:].mean()) if n > 1 else 0.0,
             "mean_iterations": float(its[1:].mean()) if n > 1 else 0.0,
             "mean_associations": float(ass[1:].mean()) if n > 1 else 0.0,
             "track_s": float(track_s), "track_cpu_s": float(track_cpu_s), "rebuild_s": float(smap.rebuild_s),
             "wall_s": float(wall_s), "cpu_s": float(cpu_s),
             "frames_per_cpu_s": float(n / cpu_s) if cpu_s > 0 else 0.0, "kdtree": "numba (baselines.es_icp.kdtree)",
             "frame_events": int(cfg.frame_events)}
    return EsIcpResult(t_us=t, q=q, inliers=inl, iterations=its, associations=ass, failed=failed, keyframe=kf,
                       stats=stats)


def _config(config: EsIcpConfig | dict | None) -> EsIcpConfig:
    if config is None:
        return EsIcpConfig()
    if isinstance(config, EsIcpConfig):
        return config
    if isinstance(config, dict):
        from panoscan.config import from_dict

        return from_dict(EsIcpConfig, config)
    raise PanoScanError(f"es-icp: config must be an EsIcpConfig, a dict or None, got {type(config).__name__}")


def estimate(scene_or_events: Any, camera: Any = None, config: EsIcpConfig | dict | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """The ES-ICP trajectory ``(t_us, q)`` of a scene or of events and their camera.

    ``t_us`` int64 [N] strictly increasing, ``q`` float64 [N, 4] (w, x, y, z) camera-to-world, first pose the identity. See :func:`run` for the arguments and errors.
    """
    return run(scene_or_events, camera, config).trajectory

