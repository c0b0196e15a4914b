"""The event side of the reference-free metrics: :class:`EventContext`, built once per scene and cached."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.metrics.reference_free.config import CONTEXT_VERSION, ContextConfig, SensorTransform
from benchmark.metrics.reference_free.density import masks_for, observed_density
from benchmark.metrics.reference_free.maps import pixel_weights
from benchmark.metrics.reference_free.metrics import js_chance_level
from benchmark.metrics.reference_free.motion import motion_tensor
from panoscan.errors import FormatError, PanoScanError


# ------------------------------------------------------------------------------------------ event side
@dataclass(eq=False)
class EventContext:
    """Event-side inputs of one scene on an H x W panorama, built once and shared by every method.

    Attributes:
        H, W: panorama shape.
        E: H x W bilinear unsigned event votes.
        M: H x W x 2 x 2 motion tensor (order u, v), ``sum rho dt v v^T / |v|``.
        S: H x W coverage ``sum rho |v| dt`` (= trace M).
        coverage: H x W bool scene coverage mask (the scene's ``gt_mask``, else ``S > 0``).
        omega0, omega1, omega: event-side masks without a method mask (see the module docstring).
        w: H x W weights cos(theta).
        E_n: observed per-pass density on ``omega`` (no method mask).
        sensor: the lin-log parameters of the ``"sensor"`` transform.
        config: how the context was built.
        pairs: E-PE event pairs, ``(N, 5)`` float32 (u0, v0, u1, v1, o), or None.
        info: JSON-able facts (event counts, hot pixels, time range, steps, timings, key).
    """

    H: int
    W: int
    E: np.ndarray
    M: np.ndarray
    S: np.ndarray
    coverage: np.ndarray
    sensor: SensorTransform = field(default_factory=SensorTransform)
    config: ContextConfig = field(default_factory=ContextConfig)
    pairs: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    omega0: np.ndarray = field(init=False, repr=False)
    omega1: np.ndarray = field(init=False, repr=False)
    omega: np.ndarray = field(init=False, repr=False)
    w: np.ndarray = field(init=False, repr=False)
    E_n: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        H, W = int(self.H), int(self.W)
        self.H, self.W = H, W
        for name, shape in (("E", (H, W)), ("S", (H, W)), ("coverage", (H, W)), ("M", (H, W, 2, 2))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise PanoScanError(f"EventContext.{name} must have shape {shape}, got {a.shape}")
        self.E = np.asarray(self.E, dtype=np.float64)
        self.S = np.asarray(self.S, dtype=np.float64)
        self.M = np.asarray(self.M, dtype=np.float64)
        self.coverage = np.asarray(self.coverage).astype(bool)
        self.w = pixel_weights(H, W)
        self.omega0, self.omega1, self.omega = masks_for(self, None)
        self.E_n = observed_density(self, self.omega1)

    def __repr__(self) -> str:
        n = self.info.get("num_events")
        return (f"EventContext({self.H}x{self.W}, events={n}, evaluated px={int(self.omega.sum())}, "
                f"sensor={self.sensor})")

    # ---- construction
    @classmethod
    def from_arrays(cls, events: np.ndarray | Iterable[np.ndarray], camera: Any, traj_t_us: np.ndarray,
                    traj_q: np.ndarray, H: int, W: int, coverage_mask: np.ndarray | None = None, *,
                    sensor: SensorTransform | None = None, config: ContextConfig | None = None,
                    t_range_us: tuple[int, int] | None = None, progress: bool = False) -> EventContext:
        """Build the context from events (an array, or an iterable of sorted chunks) and a trajectory.

        Args:
            events: EVENT_DTYPE array or an iterable of chunks (a re-iterable one, e.g. a list, is needed
                when the hot-pixel filter is on: it reads the events twice).
            camera: a :class:`panoscan.geometry.Camera`.
            traj_t_us: [N] reference trajectory times (us).
            traj_q: [N, 4] its camera-to-world quaternions.
            H: panorama rows.
            W: panorama columns (2 H).
            coverage_mask: the scene's coverage (``gt_mask``); None uses S > 0.
            sensor: lin-log parameters (defaults: 255 DN at white, knee 20 DN).
            config: build options.
            t_range_us: the scan's time range for M and S; None uses the first and last event.
            progress: show a tqdm bar over event chunks.
        """
        return _build_context(events, camera, traj_t_us, traj_q, H, W, coverage_mask, sensor=sensor,
                              config=config, t_range_us=t_range_us, progress=progress)

    @classmethod
    def from_scene(cls, scene: Any, H: int | None = None, W: int | None = None, *,
                   sensor: SensorTransform | None = None, config: ContextConfig | None = None,
                   cache: str | Path | None = None, progress: bool = False) -> EventContext:
        """Build (or load from ``cache``) the context of a scene file.

        Args:
            scene: a :class:`panoscan.format.Scene`, or the path of a scene file.
            H: panorama rows; None (with W None) uses the scene's ground-truth shape.
            W: panorama columns.
            sensor: lin-log parameters; None reads them from the scene's simulator attributes.
            config: build options.
            cache: an ``.npz`` path: loaded when its key (scene file, size, mtime, event count, shape,
                config, sensor, version) matches, else built and written there.
            progress: show a tqdm bar.
        """
        opened = None
        if isinstance(scene, (str, Path)):
            from panoscan.format import Scene

            opened = scene = Scene(scene)
        try:
            if H is None or W is None:
                shape = getattr(scene, "pano_shape", None)
                if shape is None:
                    raise PanoScanError(f"{getattr(scene, 'path', scene)}: no ground-truth panorama to take "
                                        "the panorama shape from; pass H and W")
                H, W = (int(x) for x in shape)
            H, W = int(H), int(W)
            sensor = sensor or SensorTransform.from_attrs(getattr(scene, "attrs", None))
            config = config or ContextConfig()
            key = _scene_key(scene, H, W, sensor, config)
            if cache is not None and Path(cache).is_file():
                try:
                    ctx = cls.load(cache)
                    if ctx.info.get("key") == key:
                        return ctx
                except (FormatError, OSError, KeyError, ValueError):
                    pass
            t_us, q = scene.trajectory
            cov = None
            try:
                gm = scene.gt_mask
                if gm is not None and np.asarray(gm).shape == (H, W):
                    cov = np.asarray(gm) > 0
            except (AttributeError, KeyError, PanoScanError):
                cov = None
            chunk = max(config.batch, config.chunk - config.chunk % config.batch)
            tr = getattr(scene, "t_range_us", None)
            ctx = _build_context(_ReIter(lambda: scene.iter_events(chunk=chunk)), scene.camera, t_us, q, H, W,
                                 cov, sensor=sensor, config=config,
                                 t_range_us=tuple(int(x) for x in tr) if tr is not None else None,
                                 progress=progress, num_events=getattr(scene, "num_events", None))
            ctx.info["key"] = key
            ctx.info["scene_id"] = str(getattr(scene, "attrs", {}).get("scene_id", ""))
            if cache is not None:
                ctx.save(cache)
            return ctx
        finally:
            if opened is not None and hasattr(opened, "close"):
                opened.close()

    # ---- persistence
    def save(self, path: str | Path) -> Path:
        """Write the context to an ``.npz`` (atomically: a temporary name, then renamed)."""
        import os

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"version": CONTEXT_VERSION, "H": self.H, "W": self.W,
                "sensor": dataclasses.asdict(self.sensor), "config": dataclasses.asdict(self.config),
                "info": self.info}
        arrays: dict[str, np.ndarray] = {"E": self.E, "M": self.M, "S": self.S, "coverage": self.coverage}
        if self.pairs is not None:
            arrays["pairs"] = self.pairs
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta, default=_json_default)), **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> EventContext:
        """Read a context written by :meth:`save`.

        Raises:
            FormatError: the file is not such a context or has another version.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("version") != CONTEXT_VERSION:
                    raise FormatError(f"{path}: event context version {meta.get('version')!r}, "
                                      f"expected {CONTEXT_VERSION}")
                arrays = {k: z[k] for k in ("E", "M", "S", "coverage")}
                pairs = z["pairs"] if "pairs" in z.files else None
        except (OSError, ValueError, KeyError) as exc:
            raise FormatError(f"{path}: not an event context file ({exc})") from exc
        return cls(H=meta["H"], W=meta["W"], sensor=SensorTransform(**meta["sensor"]),
                   config=ContextConfig(**meta["config"]), pairs=pairs, info=meta["info"], **arrays)

    # ---- derived values
    def chance_level(self, mask: np.ndarray | None = None) -> float:
        """JS_0 on the masks of ``mask`` (see :func:`js_chance_level`)."""
        return js_chance_level(self, mask)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class _ReIter:
    """An iterable that calls a factory on each iteration (so events can be read twice)."""

    def __init__(self, factory: Any) -> None:
        self.factory = factory

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.factory())


def _scene_key(scene: Any, H: int, W: int, sensor: SensorTransform, config: ContextConfig) -> str:
    path = getattr(scene, "path", None)
    stat: list[Any] = []
    if path is not None and Path(path).is_file():
        st = Path(path).stat()
        stat = [Path(path).name, st.st_size, st.st_mtime_ns]
    blob = json.dumps([CONTEXT_VERSION, stat, int(getattr(scene, "num_events", -1)), H, W,
                       dataclasses.asdict(sensor), dataclasses.asdict(config),
                       str(getattr(scene, "attrs", {}).get("scene_id", ""))], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _iter_chunks(events: np.ndarray | Iterable[np.ndarray], chunk: int) -> Iterator[np.ndarray]:
    if isinstance(events, np.ndarray):
        for i in range(0, len(events), chunk):
            yield events[i:i + chunk]
    else:
        for ev in events:
            ev = np.asarray(ev)
            for i in range(0, len(ev), chunk):
                yield ev[i:i + chunk]


def _check_event_chunk(ev: np.ndarray, w: int, h: int) -> None:
    if ev.dtype.names is None or not {"x", "y", "t", "p"} <= set(ev.dtype.names):
        raise PanoScanError(f"events must be a structured array with fields x, y, t, p, got {ev.dtype}")
    if len(ev) and (int(ev["x"].max()) >= w or int(ev["y"].max()) >= h):
        raise PanoScanError(f"event coordinates outside the {w} x {h} sensor "
                            f"(max x {int(ev['x'].max())}, max y {int(ev['y'].max())})")


def _hot_pixels(events: Any, w: int, h: int, chunk: int, k: float) -> tuple[np.ndarray, dict[str, Any]]:
    counts = np.zeros(w * h, dtype=np.int64)
    for ev in _iter_chunks(events, chunk):
        _check_event_chunk(ev, w, h)
        counts += np.bincount(ev["y"].astype(np.int64) * w + ev["x"], minlength=w * h)
    q1, q3 = np.percentile(counts, [25, 75])
    limit = q3 + k * (q3 - q1)
    hot = counts > limit
    keep = (~hot).reshape(h, w).astype(np.uint8)
    idx = np.flatnonzero(hot)
    info = {"hot_pixel_limit": float(limit), "hot_pixels": int(hot.sum()),
            "hot_pixel_events": int(counts[hot].sum()),
            "hot_pixel_xy": [[int(i % w), int(i // w)] for i in idx[:1000]]}
    return keep, info


def _build_context(events: Any, camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int,
                   coverage_mask: np.ndarray | None, *, sensor: SensorTransform | None,
                   config: ContextConfig | None, t_range_us: tuple[int, int] | None,
                   progress: bool, num_events: int | None = None) -> EventContext:
    from benchmark.metrics.reference_free import _kernels as K
    from panoscan.geometry import events_to_directions

    H, W = int(H), int(W)
    if H < 4 or W != 2 * H:
        raise PanoScanError(f"panorama shape must be H x 2H with H >= 4, got {H} x {W}")
    config = config or ContextConfig()
    sensor = sensor or SensorTransform()
    traj_t_us = np.asarray(traj_t_us, dtype=np.int64)
    traj_q = np.asarray(traj_q, dtype=np.float64)
    if traj_t_us.ndim != 1 or traj_q.shape != (traj_t_us.shape[0], 4) or traj_t_us.shape[0] < 2:
        raise PanoScanError(f"trajectory needs t [N >= 2] and q [N, 4], got {traj_t_us.shape} and "
                            f"{traj_q.shape}")
    w, h = int(camera.width), int(camera.height)
    info: dict[str, Any] = {"H": H, "W": W, "camera": [w, h]}
    t_start = time.perf_counter()
    keep = np.ones((h, w), dtype=np.uint8)
    if config.hot_pixel_filter:
        keep, hot = _hot_pixels(events, w, h, config.chunk, config.hot_pixel_iqr)
        info.update(hot)
    E = np.zeros((H, W))
    pair_every = 0
    cap = 0
    total = 0
    if config.max_pairs > 0:
        # Candidate pairs < events: keep every k-th so that about max_pairs survive (the first max_pairs
        # when the count is unknown).
        if isinstance(events, np.ndarray):
            n_est = len(events)
        elif isinstance(events, (list, tuple)):
            n_est = sum(len(e) for e in events)
        else:
            n_est = num_events
        cap = config.max_pairs
        pair_every = max(1, math.ceil(n_est / cap)) if n_est else 1
    pu0 = np.zeros(cap, np.float32)
    pv0 = np.zeros(cap, np.float32)
    pu1 = np.zeros(cap, np.float32)
    pv1 = np.zeros(cap, np.float32)
    po = np.zeros(cap, np.int32)
    npairs = np.zeros(1, np.int64)
    cand = np.zeros(1, np.int64)
    last_t = np.full((h, w), -1, np.int64)
    last_u = np.zeros((h, w))
    last_v = np.zeros((h, w))
    open_pair = np.full((h, w), -1, np.int64)
    t_lo, t_hi = None, None
    batch = config.batch
    chunk = max(batch, config.chunk - config.chunk % batch)
    it: Iterable[np.ndarray] = _iter_chunks(events, chunk)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="event map", unit="chunk")
    for ev in _chain_aligned(it, batch, chunk):
        _check_event_chunk(ev, w, h)
        if len(ev) == 0:
            continue
        total += len(ev)
        t_lo = int(ev["t"][0]) if t_lo is None else t_lo
        t_hi = int(ev["t"][-1])
        if config.hot_pixel_filter:
            ev = ev[keep[ev["y"], ev["x"]] > 0]
            if len(ev) == 0:
                continue
        d = events_to_directions(ev, camera, traj_t_us, traj_q, batch=batch)
        # the docs/FORMAT.md mapping, vectorised (libm beats numba's scalar atan2); phi in (-pi, pi].
        u = np.arctan2(d[:, 0], d[:, 2])
        u[u <= -math.pi] = math.pi
        u *= W / (2 * math.pi)
        u += 0.5 * W
        v = np.arcsin(np.clip(d[:, 1], -1.0, 1.0))
        v *= H / math.pi
        v += 0.5 * H
        del d
        K.accumulate_events(u, v, np.ascontiguousarray(ev["x"]), np.ascontiguousarray(ev["y"]),
                            np.ascontiguousarray(ev["t"]).astype(np.int64),
                            np.ascontiguousarray(ev["p"]).astype(np.int32), E, last_t, last_u, last_v,
                            open_pair, pair_every, cand, pu0, pv0, pu1, pv1, po, npairs)
    info["num_events"] = int(total)
    info["num_events_used"] = int(round(E.sum()))  # votes that stayed inside the rows
    info["t_event_range_us"] = [t_lo, t_hi]
    info["time_event_map_s"] = time.perf_counter() - t_start
    if t_range_us is None:
        if t_lo is None:
            raise PanoScanError("no events and no time range: cannot build the event context")
        t_range_us = (t_lo, t_hi)
    t1 = time.perf_counter()
    M, S, steps = motion_tensor(camera, traj_t_us, traj_q, H, W, t_range_us, config=config)
    info["time_motion_s"] = time.perf_counter() - t1
    info["motion_steps"] = steps
    info["t_range_us"] = [int(t_range_us[0]), int(t_range_us[1])]
    pairs = None
    if config.max_pairs > 0:
        k = int(npairs[0])
        pairs = np.stack([pu0[:k], pv0[:k], pu1[:k], pv1[:k], po[:k].astype(np.float32)], axis=1)
        info["pairs"] = k
        info["pair_every"] = pair_every
        info["pair_candidates"] = int(cand[0])
    cov = (S > 0) if coverage_mask is None else np.asarray(coverage_mask).astype(bool)
    if cov.shape != (H, W):
        raise PanoScanError(f"coverage mask must have shape {(H, W)}, got {cov.shape}")
    info["coverage_source"] = "S > 0" if coverage_mask is None else "given"
    ctx = EventContext(H=H, W=W, E=E, M=M, S=S, coverage=cov, sensor=sensor, config=config, pairs=pairs,
                       info=info)
    info["time_total_s"] = time.perf_counter() - t_start
    return ctx


def _chain_aligned(chunks: Iterable[np.ndarray], batch: int, chunk: int) -> Iterator[np.ndarray]:
    """Re-cut a chunk stream so every chunk but the last is a multiple of ``batch`` (stable batches)."""
    rest: np.ndarray | None = None
    for ev in chunks:
        if rest is not None and len(rest):
            ev = np.concatenate([rest, ev])
        n = len(ev) - len(ev) % batch
        if n:
            yield ev[:n]
        rest = ev[n:]
    if rest is not None and len(rest):
        yield rest
