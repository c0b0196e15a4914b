"""``panoscan generate``: scene -> scan -> frames -> events -> scene file, for a whole dataset.

Every scene is a pure function of the dataset config and its index: its seeds come from
``SeedSequence(seed, spawn_key=(index,))``, so scene k is reproducible alone and the same on one worker,
a pool or a Dask cluster. Scene files are written under a temporary name and renamed when complete; the
manifest lists completed scenes with their checksums, so rerunning the same command resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import os
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.config import apply_overrides, to_dict
from panoscan.dataset import (
    MANIFEST_SCHEMA_VERSION,
    SPLITS,
    last_command,
    load_manifest,
    scene_id,
    write_json_atomic,
    write_splits,
)
from panoscan.errors import PanoScanError, unknown_name
from panoscan.format import Scene, SceneWriter, file_sha256, validate
from panoscan.geometry import Camera, coverage_mask, view_extent
from panoscan.pipeline.dataset_card import write_card
from panoscan.pipeline.execution import Executor, WorkerDied, check_interrupt, interruptible, run_tasks
from panoscan.provenance import provenance
from panoscan.trajectories import sample_scan
from renderers import create as create_renderer
from renderers.base import Renderer
from renderers.gt import gt_luma
from renderers.sampling import DEFAULT_MAX_PX, DEFAULT_MIN_RATE_HZ, plan_render_times
from renderers.sources import open_source
from simulator import EventSimulator, SimulatorConfig
from simulator.config import RandomizationRanges

__all__ = [
    "MANIFEST_SCHEMA_VERSION", "SPLITS", "GenerateConfig", "PRESETS", "preset_config", "scene_id",
    "scene_split", "scene_seeds", "resolve_sensor", "make_scene", "generate", "GenerateReport",
    "load_manifest", "last_command", "config_hash", "pending_indices", "scene_record", "draw_scan",
]


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that decides a dataset's content (how it is scheduled is not part of it).

    Attributes:
        n: number of scenes.
        n_test: scenes 0 .. n_test-1 form the test split (scenes are i.i.d., so the first ones are a fair
            sample, and adding scenes later never moves a test scene).
        val_fraction: probability that a non-test scene is drawn into val (a seeded per-scene coin, so a
            scene's split never depends on n).
        seed: the global seed.
        source: scene source spec: a registry name (``procedural``, ``synthetic``) or ``folder:PATH``.
        source_config: keyword overrides for the source's config.
        sensor: the camera's optics: a :meth:`panoscan.geometry.Camera.preset` name (``dvxplorer``,
            ``davis346``, ...: size, intrinsics, distortion) or ``pinhole:WxH:HFOV_DEG``. Not the pixel model.
        scan: trajectory preset (``yaw-sweep``, ``yaw-pitch-rows``, ``handheld``, ``mixed``).
        scan_overrides: overrides of the scan preset's config fields (e.g. ``{"duration_s": 1.0}``).
        renderer: renderer name (``remap`` or ``mitsuba``).
        renderer_config: keyword overrides for the renderer.
        sim_preset: the pixel model: a :meth:`simulator.SimulatorConfig.preset` name (thresholds, noise,
            filters); None draws per-scene parameters (threshold diversity) when ``threshold_diversity`` is on,
            else uses ``clean``. The ``davis346`` / ``dvxplorer`` names of both tables are the same cameras:
            ``sensor`` takes their optics, ``sim_preset`` their pixel circuit; they are set independently.
        threshold_diversity: draw contrast thresholds, noise and filter parameters per scene.
        sim_overrides: fixed overrides applied after the preset or the draw.
        gt_height: ground-truth panorama height (W = 2H).
        max_px: the largest image motion of any sensor pixel between two rendered frames (bounded along each
            trajectory segment's own rotation axis: ``renderers.sampling``). 1 pixel is v2e's rule (its
            ``--auto_timestamp_resolution`` interpolates until the largest flow between frames is one
            pixel), the simulator the paper made PanoScan with; ESIM samples at 0.5. Against a 0.125-pixel
            reference, a generator draw's per-pixel event counts differ by 0.49 % at 1 and 0.17 % at 0.5,
            the p95 event-time error is 0.79 ms against 0.29 ms (tests/perf/perf_sampling.py), for half the
            frames (4674 against 9286 on a paper scene's 360-degree sweep).
        min_rate_hz: the lowest render rate, whatever the motion.
        trajectory_rate_hz: sampling rate of the stored trajectory.
        white_level: the simulator input for the panorama's white: linear luminance is scaled by
            ``white_level / y_white`` before the simulator, whose sensor units put white at 1.0 (v2e's 255 DN).
        full_panoramas: render every panorama in full. Otherwise a source that can (``procedural``) renders in
            full only the rows the scan's views sample (plus a margin), bit-identical to a whole render there,
            and the rest as a preview: ground truth outside the coverage mask, which no metric scores.
        chunk_frames: frames rendered per batch (memory is O(chunk_frames x sensor)).
        store_frames: also store the rendered frames (``/frames``, ``/frames_t``) for debugging and E2VID
            training: linear luminance relative to the panorama's white (``Y / Y_white``, white = 1, as
            docs/FORMAT.md says), whatever ``white_level`` the simulator saw.
        frame_every_ms: with ``store_frames``, store only the first rendered frame of every ``frame_every_ms``
            ms since the scan's first frame (with its own time); None stores every rendered frame.
    """

    n: int = 4370
    n_test: int = 50
    val_fraction: float = 0.1
    seed: int = 0
    source: str = "procedural"
    source_config: dict[str, Any] = field(default_factory=dict)
    sensor: str = "dvxplorer"
    scan: str = "mixed"
    scan_overrides: dict[str, Any] = field(default_factory=dict)
    renderer: str = "remap"
    renderer_config: dict[str, Any] = field(default_factory=dict)
    sim_preset: str | None = None
    threshold_diversity: bool = True
    sim_overrides: dict[str, Any] = field(default_factory=dict)
    gt_height: int = 512
    max_px: float = DEFAULT_MAX_PX
    min_rate_hz: float = DEFAULT_MIN_RATE_HZ
    trajectory_rate_hz: float = 1000.0
    white_level: float = 1.0
    full_panoramas: bool = False
    chunk_frames: int = 32
    store_frames: bool = False
    frame_every_ms: float | None = None

    def __post_init__(self) -> None:
        if int(self.n) < 1:
            raise PanoScanError(f"--n must be >= 1, got {self.n}")
        if not 0 <= int(self.seed) < 2**63:
            raise PanoScanError(f"--seed must be an integer in [0, 2^63), got {self.seed}")
        if not 0 <= int(self.n_test) <= int(self.n):
            raise PanoScanError(f"--test must be in [0, n={self.n}], got {self.n_test}")
        if not 0.0 <= float(self.val_fraction) < 1.0:
            raise PanoScanError(f"--val must be a fraction in [0, 1), got {self.val_fraction}")
        if int(self.gt_height) < 8:
            raise PanoScanError(f"gt_height must be >= 8, got {self.gt_height}")
        if not float(self.max_px) > 0:
            raise PanoScanError(f"max_px must be > 0, got {self.max_px}")
        if int(self.chunk_frames) < 1:
            raise PanoScanError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        if float(self.white_level) <= 0:
            raise PanoScanError(f"white_level must be > 0, got {self.white_level}")
        if self.frame_every_ms is not None:
            if not float(self.frame_every_ms) * 1000.0 >= 1.0:
                raise PanoScanError(f"--frame-every-ms must be >= 0.001 (one microsecond), got {self.frame_every_ms}")
            if not self.store_frames:
                raise PanoScanError("--frame-every-ms needs --frames (it says which rendered frames to store)")


#: Named configurations. ``paper`` is PanoScan as the E2Pano paper describes it; ``quick`` is what
#: ``make demo`` runs (a few minutes); ``e2pano-train`` is E2Pano's training set; ``tiny`` runs in seconds for tests.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": {
        "n": 4, "n_test": 2, "val_fraction": 0.25, "sensor": "davis240", "scan": "yaw-sweep",
        "scan_overrides": {"speed_dps": [25.0, 30.0], "yaw_extent_deg": [180.0, 180.0]},
        "source_config": {"height": 512},
        "gt_height": 256,
    },
    # E2Pano's `cpu` training set (`make train-e2pano`): the quick preset's scenes with their own seed (disjoint
    # from a quick dataset of seed 0), no test split.
    "e2pano-train": {
        "n": 128, "n_test": 0, "val_fraction": 0.1, "seed": 1, "sensor": "davis240", "scan": "yaw-sweep",
        "scan_overrides": {"speed_dps": [25.0, 30.0], "yaw_extent_deg": [180.0, 180.0]},
        "source_config": {"height": 512},
        "gt_height": 256,
    },
    "tiny": {
        "n": 4, "n_test": 1, "val_fraction": 0.34, "source": "synthetic", "source_config": {"height": 128},
        "sensor": "pinhole:64x48:60", "scan": "yaw-sweep",
        "scan_overrides": {"duration_s": 1.0, "speed_dps": [20.0, 30.0]}, "gt_height": 64,
        "min_rate_hz": 200.0,
    },
}


def preset_config(name: str, **overrides: Any) -> GenerateConfig:
    """The config of a named preset with some fields replaced."""
    if name not in PRESETS:
        raise unknown_name("generate preset", name, list(PRESETS))
    base = dataclasses.replace(GenerateConfig(), **PRESETS[name])
    return dataclasses.replace(base, **overrides) if overrides else base


#: Bumped when scene content changes in a way that no configuration field shows (a new algorithm);
#: what each version changed: docs/CHANGELOG.md.
CONTENT_VERSION = 4


def effective_defaults(cfg: GenerateConfig) -> dict[str, Any]:
    """What a config leaves to its parts, which decides scene content as much as the config itself.

    That is the simulator's defaults and draw ranges, the resolved renderer and source configs, and
    :data:`CONTENT_VERSION`. A release that changes any of them makes other scenes, so they are part of
    :func:`config_hash`: a dataset is never resumed with mixed content.
    """
    source_config = getattr(_source(cfg), "config", None)
    return {"content_version": CONTENT_VERSION, "simulator": to_dict(SimulatorConfig()),
            "ranges": to_dict(RandomizationRanges()), "renderer": to_dict(_renderer(cfg).config),
            "source": to_dict(source_config) if dataclasses.is_dataclass(source_config) else None}


def config_hash(cfg: GenerateConfig) -> str:
    """A digest of everything that decides scene content (``n`` excluded: adding scenes keeps the others)."""
    d = to_dict(cfg)
    d.pop("n")
    if d.get("frame_every_ms") is None:
        d.pop("frame_every_ms", None)  # the field's default: datasets made before it keep their hash
    d["effective_defaults"] = effective_defaults(cfg)
    if cfg.store_frames:
        d["frames_white"] = 1.0  # frames stored relative to Y_white (they were Y, white = Y_white, before)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def scene_seeds(seed: int, index: int) -> dict[str, Any]:
    """Independent seeds of one scene's random stages, from ``SeedSequence(seed, spawn_key=(index,))``."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(int(index),))
    src, scan, sim_params, sim, split = ss.spawn(5)
    return {
        "source": int(src.generate_state(1, np.uint32)[0]),
        "scan": np.random.default_rng(scan),
        "sim_params": np.random.default_rng(sim_params),
        "simulator": int(sim.generate_state(1, np.uint32)[0]),
        "split_u": float(np.random.default_rng(split).random()),
        "entropy": int(seed),
    }


def draw_scan(cfg: GenerateConfig, rng: np.random.Generator) -> Any:
    """The scan ``cfg`` draws from ``rng`` (a scene's is ``scene_seeds(seed, index)["scan"]``).

    ``file:PATH`` re-plays a recorded trajectory (:func:`panoscan.trajectory_files.trajectory_from_file`;
    scan overrides ``time_scale``, ``anchor``, ``camera_axes``, ``format``, ``max_translation_m``).
    """
    if cfg.scan.startswith("file:"):  # a preset's own scan overrides (e.g. duration_s) describe drawn scans
        from panoscan.trajectories import SCAN_PRESETS, scan_config
        from panoscan.trajectory_files import trajectory_from_file

        drawn = {f.name for p in SCAN_PRESETS for f in dataclasses.fields(scan_config(p))}
        args = {k: v for k, v in dict(cfg.scan_overrides).items() if k not in drawn}
        return trajectory_from_file(cfg.scan[5:], rate_hz=cfg.trajectory_rate_hz, **args)
    return sample_scan(cfg.scan, rng, rate_hz=cfg.trajectory_rate_hz, **dict(cfg.scan_overrides))


def scene_split(cfg: GenerateConfig, index: int) -> str:
    """The split of scene ``index``: test for the first ``n_test``, else a seeded coin for val."""
    if index < cfg.n_test:
        return "test"
    return "val" if scene_seeds(cfg.seed, index)["split_u"] < cfg.val_fraction else "train"


def resolve_sensor(spec: str) -> Any:
    """A :class:`panoscan.geometry.Camera` from a preset name, ``pinhole:WxH:HFOV_DEG`` or ``file:PATH``.

    ``file:PATH`` is a calibration file that states its size (ROS camera_info / Kalibr YAML, Camera JSON;
    :func:`panoscan.calibration_files.read_calibration_file`).
    """
    if spec.startswith("file:"):
        from panoscan.calibration_files import read_calibration_file

        return read_calibration_file(spec[5:])
    if spec.startswith("pinhole:"):
        try:
            _, size, fov = spec.split(":")
            w, h = (int(v) for v in size.lower().split("x"))
            return Camera.pinhole(w, h, float(fov))
        except ValueError:
            raise PanoScanError(f"sensor {spec!r}: expected pinhole:WxH:HFOV_DEG, e.g. pinhole:64x48:60") from None
    return Camera.preset(spec)


def simulator_config(cfg: GenerateConfig, rng: np.random.Generator) -> Any:
    """The simulator parameters of one scene: a preset, or a per-scene draw (threshold diversity)."""
    if cfg.sim_preset is not None:
        sim_cfg = SimulatorConfig.preset(cfg.sim_preset)
    elif cfg.threshold_diversity:
        sim_cfg = SimulatorConfig.randomized(rng)
    else:
        sim_cfg = SimulatorConfig.preset("clean")
    return apply_overrides(sim_cfg, dict(cfg.sim_overrides)) if cfg.sim_overrides else sim_cfg


# --- per-process caches (a worker makes many scenes with one source and one renderer) -----------------
_CACHE: dict[str, Any] = {}


def _cached(key: str, make: Callable[[], Any]) -> Any:
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


class _Stages:
    """Wall-clock seconds per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, name: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - t0
        return now


def _source(cfg: GenerateConfig) -> Any:
    """The config's scene source, opened once per process."""
    return _cached(f"source:{cfg.source}:{json.dumps(cfg.source_config, sort_keys=True)}",
                   lambda: open_source(cfg.source, **cfg.source_config))


def _renderer(cfg: GenerateConfig) -> Any:
    """The config's renderer, created once per process."""
    return _cached(f"renderer:{cfg.renderer}:{json.dumps(cfg.renderer_config, sort_keys=True)}",
                   lambda: create_renderer(cfg.renderer, **cfg.renderer_config))


def _takes(fn: Any, name: str) -> bool:
    """Whether ``fn`` has a parameter ``name`` (a scene source's optional ``visible``)."""
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _fills(renderer: Any) -> bool:
    """Whether ``renderer.render`` takes an ``out`` array to fill: every :class:`renderers.base.Renderer` does."""
    return isinstance(renderer, Renderer)


def preflight(cfg: GenerateConfig) -> None:
    """Resolve every named part of a config (sensor, scan, renderer, source, simulator) before any work.

    A typo then fails once, with the known names, instead of once per scene.
    """
    resolve_sensor(cfg.sensor)
    draw_scan(cfg, np.random.default_rng(0))
    simulator_config(cfg, np.random.default_rng(0))
    _renderer(cfg)
    source = _source(cfg)
    if len(source) == 0:
        raise PanoScanError(f"scene source {cfg.source!r} has no panoramas")


#: Added to each side of the band of heights a scan sees before it is handed to the source (a fraction of
#: the height: 1 degree, 11 rows of a 2048-row panorama; the renderer's filter reaches ~2 rows).
VISIBLE_MARGIN = 1.0 / 180.0


def _visible_hint(source: Any, camera: Any, traj: Any) -> dict[str, Any]:
    """``{"visible": (v0, v1)}`` for a source whose ``panorama`` takes the band of heights the scan sees."""
    if not _takes(source.panorama, "visible"):
        return {}
    v0, v1 = view_extent(camera, traj.q)
    return {"visible": (max(0.0, v0 - VISIBLE_MARGIN), min(1.0, v1 + VISIBLE_MARGIN))}


def _check_full_rows(pano: Any, mask: np.ndarray, height: int) -> None:
    """Raise unless every covered ground-truth row lies in the rows the source rendered in full."""
    full = (pano.meta or {}).get("full_rows")
    rows = np.flatnonzero(mask.any(axis=1))
    if full is None or not len(rows):
        return
    top, bottom = rows[0] * height / mask.shape[0], (rows[-1] + 1) * height / mask.shape[0]
    if top < full[0] or bottom > full[1]:
        raise PanoScanError(f"the scan covers panorama rows {top:.0f}..{bottom:.0f}, but the source rendered only "
                            f"rows {full[0]}..{full[1]} in full (a bug: please report it)")


def _scene_panorama(cfg: GenerateConfig, source: Any, camera: Any, traj: Any, index: int, seed: Any
                    ) -> tuple[Any, np.ndarray, np.ndarray]:
    """Scene ``index``'s panorama (rendered where ``traj`` looks), its luminance, and that scaled to ``white_level``.

    One cache slot: a dry run renders its panorama once. The panorama is kept without its RGB (the scan
    uses luminance only, ~100 MB less).
    """
    n_src = len(source)
    hint = {} if cfg.full_panoramas else _visible_hint(source, camera, traj)
    key = (cfg.source, json.dumps(cfg.source_config, sort_keys=True), index, seed, tuple(hint.items()))
    if _CACHE.get("last_pano_key") != key:
        pano = source.panorama(index % n_src if n_src else index, seed, **hint)
        _CACHE["last_pano"] = dataclasses.replace(pano, rgb=None)
        del pano
        _CACHE["last_pano_key"] = key
    pano = _CACHE["last_pano"]
    lum = np.asarray(pano.luminance, dtype=np.float32)
    if lum.ndim != 2 or lum.shape[1] != 2 * lum.shape[0]:
        raise PanoScanError(f"scene source {cfg.source!r} returned a panorama of shape {lum.shape}, not H x 2H")
    return pano, lum, (lum * np.float32(cfg.white_level / float(pano.y_white))).astype(np.float32)


def make_scene(cfg: GenerateConfig, index: int, out_dir: str | os.PathLike[str], *,
               max_frames: int | None = None) -> dict[str, Any]:
    """Generate scene ``index`` into ``out_dir/scenes/<id>.h5``; return its manifest record.

    ``max_frames`` stops after that many frames (used by ``--dry-run`` to calibrate); such a scene is
    not a dataset scene. Memory is bounded by one chunk of frames and one panorama, whatever the scan length.
    """
    stages = _Stages()
    t0 = time.perf_counter()
    sid = scene_id(index)
    seeds = scene_seeds(cfg.seed, index)
    split = scene_split(cfg, index)
    source = _source(cfg)
    renderer = _renderer(cfg)
    camera = resolve_sensor(cfg.sensor)
    t0 = stages.add("setup", t0)

    traj = draw_scan(cfg, seeds["scan"])
    t0 = stages.add("scan", t0)

    pano, lum, scaled = _scene_panorama(cfg, source, camera, traj, index, seeds["source"])
    t0 = stages.add("source", t0)

    times = plan_render_times(traj, camera, max_px=cfg.max_px, min_rate_hz=cfg.min_rate_hz)
    if max_frames is not None:
        times = times[: int(max_frames)]
    sim_cfg = simulator_config(cfg, seeds["sim_params"])
    sim = EventSimulator(camera.width, camera.height, sim_cfg, seed=seeds["simulator"])
    t0 = stages.add("scan", t0)

    final = Path(out_dir) / "scenes" / f"{sid}.h5"
    final.parent.mkdir(parents=True, exist_ok=True)
    n_events = 0
    n_pos = 0
    # one frame buffer for all the chunks (a fresh array a chunk costs its page faults every time)
    buf = np.empty((int(cfg.chunk_frames), camera.height, camera.width), np.float32) if _fills(renderer) else None
    last_slot = -1  # the frame-stride slot of the last stored frame
    with SceneWriter(final, width=camera.width, height=camera.height) as writer:
        writer.write_calibration(camera)
        for start in range(0, len(times), int(cfg.chunk_frames)):
            check_interrupt()
            t_chunk = times[start:start + int(cfg.chunk_frames)]
            fill = {} if buf is None else {"out": buf[:len(t_chunk)]}
            frames = renderer.render(scaled, camera, traj.rotations(t_chunk), **fill)
            t0 = stages.add("render", t0)
            ev = sim.feed(frames, t_chunk)
            t0 = stages.add("simulate", t0)
            if len(ev):
                writer.write_events(ev)
                n_events += len(ev)
                n_pos += int(np.count_nonzero(ev["p"] > 0))
                t0 = stages.add("write", t0)
            if cfg.store_frames:
                keep, last_slot = frame_stride(t_chunk, cfg.frame_every_ms, int(times[0]), last_slot)
                if len(keep):  # the renderer saw Y * white_level / Y_white: stored relative to white
                    writer.append_frames((frames[keep] * np.float32(1.0 / cfg.white_level)).astype(np.float32),
                                         t_chunk[keep])
                t0 = stages.add("write", t0)
        writer.write_trajectory(traj.t_us, traj.q)
        H = int(cfg.gt_height)
        luma = gt_luma(lum, H, 2 * H, y_white=float(pano.y_white))
        mask = coverage_mask(camera, traj.rotations(times), H, 2 * H)
        _check_full_rows(pano, mask, lum.shape[0])
        writer.write_gt(luma, mask, y_white=float(pano.y_white))
        t0 = stages.add("gt", t0)
        writer.set_attrs(
            scene_id=sid, split=split, seed=int(cfg.seed), scene_index=int(index),
            source={"kind": cfg.source.partition(":")[0], "id": pano.id, "sha256": pano.sha256,
                    "meta": pano.meta},
            sensor=cfg.sensor, scan={"preset": traj.preset, "params": traj.params},
            simulator=to_dict(sim_cfg), simulator_seed=seeds["simulator"],
            renderer={"name": cfg.renderer, "config": cfg.renderer_config},
            white_level=float(cfg.white_level), y_white=float(pano.y_white), frames_rendered=int(len(times)),
            config_hash=config_hash(cfg), generate_config=to_dict(cfg),
        )
    t0 = stages.add("write", t0)
    sha = file_sha256(final)
    stages.add("checksum", t0)
    rec = scene_record(index, split, final, sha, n_events=n_events, n_pos=n_pos, traj=traj, frames=len(times),
                       panorama=pano.id, thresholds=(float(sim_cfg.pos_threshold), float(sim_cfg.neg_threshold)))
    rec["timings"] = stages.seconds
    return rec


def frame_stride(t_us: np.ndarray, every_ms: float | None, t_first_us: int, last_slot: int
                 ) -> tuple[np.ndarray, int]:
    """Which frames of a chunk to store: the first rendered frame of each ``every_ms`` slot since ``t_first_us``.

    Args:
        t_us: the chunk's frame times (increasing).
        every_ms: the stride (None: every frame).
        t_first_us: the scan's first frame time (slot 0 starts there).
        last_slot: the slot of the last frame stored so far (-1 before the first).

    Returns:
        (indices into the chunk, the slot of the last stored frame after it).
    """
    t = np.asarray(t_us, dtype=np.int64)
    if every_ms is None or len(t) == 0:
        return np.arange(len(t)), last_slot
    slots = (t - int(t_first_us)) // max(int(round(float(every_ms) * 1000.0)), 1)
    prev = np.concatenate([[last_slot], slots[:-1]])
    return np.flatnonzero(slots > prev), max(int(slots[-1]), last_slot)


def _thresholds(sim: dict[str, Any]) -> tuple[float, float]:
    """The thresholds recorded in a scene file's ``simulator`` attribute (NaN where a file lacks them)."""
    return (float(sim.get("pos_threshold", float("nan"))), float(sim.get("neg_threshold", float("nan"))))


def scene_record(index: int, split: str, path: Path, sha: str, *, n_events: int, n_pos: int, traj: Any,
                 frames: int, panorama: str, thresholds: tuple[float, float]) -> dict[str, Any]:
    """The manifest record of a complete scene file (what DATASET.md's statistics are made of).

    ``sha256`` is the file's integrity check; ``content_sha256`` (:func:`panoscan.format.content_digest`)
    its content without creation time, the same for an identical regenerated scene: results are keyed by it.
    """
    from panoscan.format import content_digest
    duration_us = int(traj.t_us[-1] - traj.t_us[0])
    return {
        "scene_id": scene_id(index), "index": int(index), "split": split, "status": "complete",
        "file": f"scenes/{path.name}", "sha256": sha, "content_sha256": content_digest(path),
        "bytes": path.stat().st_size,
        "events": int(n_events), "positive_fraction": n_pos / n_events if n_events else 0.0,
        "duration_us": duration_us, "frames": int(frames),
        "event_rate_hz": n_events / (duration_us * 1e-6) if duration_us else 0.0,
        "panorama": panorama, "scan": traj.preset,
        "speed_dps": float(traj.max_speed_dps),
        "pos_threshold": thresholds[0], "neg_threshold": thresholds[1],
    }


def _task(payload: tuple[dict[str, Any], int, str]) -> dict[str, Any]:
    """Worker entry point: never raises for a scene's own failure; returns a failure record instead."""
    cfg_dict, index, out_dir = payload
    cfg = GenerateConfig(**cfg_dict)
    t0 = time.perf_counter()
    try:
        return make_scene(cfg, index, out_dir)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - every failure is recorded, none stops the others
        return {
            "scene_id": scene_id(index), "index": int(index), "split": scene_split(cfg, index),
            "status": "failed", "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=8)[-4000:], "seconds": time.perf_counter() - t0,
        }


# --- dataset level ------------------------------------------------------------------------------------
def _adopt(path: Path, cfg: GenerateConfig, index: int, known: dict[str, Any] | None
           ) -> tuple[dict[str, Any] | None, str]:
    """(record, "") for an existing complete scene file that is kept, or (None, why) when it must be redone.

    A file the manifest lists as complete is kept only when its SHA-256 still matches the manifest's: a
    file changed since (a flipped bit, a copy gone wrong) is redone, never re-certified. A file the manifest
    does not know (renamed into place just before a crash, so its record never came back) is kept only when
    it validates in full and was made by this config for this index; its record is rebuilt from the file.
    """
    try:
        sha = file_sha256(path)
    except PanoScanError as exc:
        return None, str(exc)
    if known and known.get("status") == "complete" and known.get("sha256"):
        if known["sha256"] == sha:
            return known, ""
        return None, f"checksum {sha[:12]}... differs from manifest.json's {str(known['sha256'])[:12]}..."
    try:
        with Scene(path) as sc:  # renamed into place only when complete: check it is ours (cheap) first
            attrs = sc.attrs
            if attrs.get("config_hash") != config_hash(cfg) or int(attrs.get("scene_index", -1)) != index:
                return None, "made by another config or for another index"
    except Exception as exc:  # noqa: BLE001 - an unreadable file is simply redone
        return None, f"unreadable ({type(exc).__name__}: {exc})"
    problems = validate(path)
    if problems:
        return None, f"not a valid scene file ({problems[0]}{f' and {len(problems) - 1} more' if len(problems) > 1 else ''})"
    with Scene(path) as sc:  # valid: the counts the record needs
        n_events = int(sc.num_events)
        n_pos = sum(int(np.count_nonzero(sc.read_field("p", i0, min(i0 + (1 << 22), n_events)) > 0))
                    for i0 in range(0, n_events, 1 << 22))
    traj = draw_scan(cfg, scene_seeds(cfg.seed, index)["scan"])
    rec = scene_record(index, scene_split(cfg, index), path, sha, n_events=n_events, n_pos=n_pos, traj=traj,
                       frames=int(attrs.get("frames_rendered", 0)), panorama=str((attrs.get("source") or {}).get("id")),
                       thresholds=_thresholds(attrs.get("simulator") or {}))
    rec["adopted"] = True
    return rec, ""


#: ``kind`` of a capture dataset's manifest (panoscan.pipeline.capture.MANIFEST_KIND; not imported: capture
#: imports this module's neighbours, and the string is part of the on-disk format).
CAPTURE_KIND = "panoscan-capture"
#: What a generate run puts into its folder before its first manifest.json (so a run stopped that early resumes).
_OWN_ENTRIES = ("scenes", "splits")


def _refuse_foreign_folder(out: Path) -> None:
    """Raise unless ``out`` is missing, empty, or holds only what generate writes before its manifest."""
    if not out.is_dir():
        return
    others = sorted(p.name for p in out.iterdir() if p.name not in _OWN_ENTRIES)
    if others:
        shown = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        raise PanoScanError(f"--out {out} is not empty and not a PanoScan dataset (no manifest.json; holds "
                            f"{shown}); give a new or empty folder")


def _resumable_manifest(cfg: GenerateConfig, out: Path) -> dict[str, Any] | None:
    """The manifest of ``out`` to resume from (None: start anew); raises when ``out`` cannot take ``cfg``."""
    if out.exists() and not out.is_dir():
        raise PanoScanError(f"--out {out} is a file, not a dataset folder; give a folder (it is created if missing)")
    manifest = load_manifest(out)
    if manifest is None:
        _refuse_foreign_folder(out)
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("scenes", {}), dict):
        raise PanoScanError(f"{out}/manifest.json is not a PanoScan dataset manifest (it holds a "
                            f"{type(manifest).__name__}); give a new or empty --out")
    kind = manifest.get("kind")
    if kind == CAPTURE_KIND:
        raise PanoScanError(f"{out} is a capture dataset (kind {CAPTURE_KIND!r}); generate does not write "
                            f"simulated scenes into it: give a new or empty --out")
    if kind != "panoscan-dataset":
        raise PanoScanError(f"{out}/manifest.json is not a PanoScan dataset manifest (kind {kind!r}, expected "
                            f"'panoscan-dataset'); give a new or empty --out")
    chash = config_hash(cfg)
    complete = [r for r in manifest.get("scenes", {}).values() if isinstance(r, dict) and r.get("status") == "complete"]
    if manifest.get("config_hash") != chash and complete:
        raise PanoScanError(
            f"{out} holds {len(complete)} scenes made with another config (hash {manifest.get('config_hash')}"
            f" != {chash}); use the same options to resume, or a new --out")
    if manifest.get("config_hash") != chash:
        return None  # nothing complete was made with the old config: start anew
    beyond = sorted(r["scene_id"] for r in complete if int(r.get("index", 0)) >= cfg.n)
    if beyond:
        raise PanoScanError(f"{out} already holds {len(beyond)} scenes beyond --n {cfg.n} (e.g. {beyond[0]}); "
                            f"use --n >= {max(int(r['index']) for r in complete) + 1}, or a new --out")
    return manifest


def pending_indices(cfg: GenerateConfig, out_dir: str | os.PathLike[str]) -> list[int]:
    """Indices of the scenes a run of ``cfg`` into ``out_dir`` would make (all of them for a new folder).

    Those are the scenes its manifest does not list as complete. Checksums are not read here; the run
    itself checks them, and redoes a file that changed.

    Raises:
        PanoScanError: ``out_dir`` is a file, or holds scenes of another config or beyond ``cfg.n``.
    """
    out = Path(out_dir)
    manifest = _resumable_manifest(cfg, out)
    recs = (manifest or {}).get("scenes", {})
    return [i for i in range(int(cfg.n)) if recs.get(scene_id(i), {}).get("status") != "complete"
            or not (out / "scenes" / f"{scene_id(i)}.h5").is_file()]


@dataclass
class GenerateReport:
    """What a generate run did."""

    out_dir: Path
    done: list[str]
    skipped: list[str]
    failed: dict[str, str]
    seconds: float
    manifest: dict[str, Any]
    redone: dict[str, str] = field(default_factory=dict)  # existing files not kept, with why

    @property
    def ok(self) -> bool:
        """True when every scene of the dataset is complete."""
        return not self.failed


def generate(cfg: GenerateConfig, out_dir: str | os.PathLike[str], *, executor: Any = None,
             progress: bool = True, command: str | None = None,
             on_record: Callable[[dict[str, Any]], None] | None = None, splits: Sequence[str] | None = None,
             preset: str | None = None) -> GenerateReport:
    """Generate (or resume) the dataset described by ``cfg`` into ``out_dir``.

    Complete scenes with valid checksums are kept; partial files are removed and redone; a scene that
    fails is recorded in the manifest with its error, and the others go on.

    ``splits`` (e.g. ``["test"]``) makes only those splits' scenes of the full configuration: each is
    byte-identical to the same scene of a full run (same config, same seeds; with ``SOURCE_DATE_EPOCH`` set
    the dates too), and only those splits' files are written. The manifest records ``splits_generated``
    (absent: all); a later run with other splits, or none (all), adds the rest. ``preset`` (the name the
    config came from) is recorded in the manifest for provenance.
    """
    executor = executor or Executor()
    out = Path(out_dir)
    manifest = _resumable_manifest(cfg, out)
    chosen = None if splits is None else sorted(set(splits))
    for sp in chosen or ():
        if sp not in SPLITS:
            raise unknown_name("split", sp, SPLITS)
    # the splits this folder holds after the run: None = all (a full run now or before, which records none)
    if chosen is None or (manifest is not None and "splits_generated" not in manifest):
        generated = None
    else:
        generated = sorted(set((manifest or {}).get("splits_generated") or []) | set(chosen))
    preset = preset or (manifest or {}).get("preset")
    chash = config_hash(cfg)
    preflight(cfg)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "splits").mkdir(exist_ok=True)
    records: dict[str, Any] = dict((manifest or {}).get("scenes", {}))
    for partial in (out / "scenes").glob("*.partial*"):
        partial.unlink()

    todo, skipped, redone = [], [], {}
    for index in range(int(cfg.n)):
        if chosen is not None and scene_split(cfg, index) not in chosen:
            continue  # another split's scene: neither made nor touched
        sid = scene_id(index)
        path = out / "scenes" / f"{sid}.h5"
        if path.exists():
            rec, why = _adopt(path, cfg, index, records.get(sid))
            if rec is not None:
                records[sid] = rec
                skipped.append(sid)
                continue
            redone[sid] = why
            records.pop(sid, None)  # its old record certified a file that is gone now
            path.unlink()
        elif records.get(sid, {}).get("status") == "complete":
            redone[sid] = "listed complete in manifest.json, but its file is missing"
            records.pop(sid)
        todo.append(index)
    for sid in [s for s in records if int(records[s].get("index", 0)) >= cfg.n]:
        records.pop(sid)  # failed records beyond a smaller --n: not part of this dataset

    started = time.perf_counter()
    created = (manifest or {}).get("created") or provenance()["created"]
    history = list((manifest or {}).get("runs", []))
    history.append({"command": command, "started": provenance()["created"], "todo": len(todo),
                    "executor": {"workers": executor.workers, "scheduler": executor.scheduler}})

    def snapshot() -> dict[str, Any]:
        counts = {s: 0 for s in SPLITS}
        for rec in records.values():
            if rec.get("status") == "complete":
                counts[rec["split"]] += 1
        return {
            "schema_version": MANIFEST_SCHEMA_VERSION, "kind": "panoscan-dataset", "config": to_dict(cfg),
            "config_hash": chash, "seed": int(cfg.seed), "n": int(cfg.n), "counts": counts,
            "failed": sorted(s for s, r in records.items() if r.get("status") != "complete"),
            "created": created, "provenance": provenance(), "runs": history,
            **({} if generated is None else {"splits_generated": generated}),
            **({"preset": preset} if preset else {}),
            "scenes": dict(sorted(records.items())),
        }

    _write_splits(cfg, out, generated)
    write_json_atomic(out / "manifest.json", snapshot())
    done: list[str] = []
    failed: dict[str, str] = {}
    bar = _progress(len(todo), progress)
    last_write = time.monotonic()
    n_events = 0
    payloads = [(to_dict(cfg), i, str(out)) for i in todo]
    try:
        with interruptible():  # Ctrl-C stops at the next chunk even if its first raise is lost
            for payload, rec in run_tasks(_task, payloads, executor):
                index = payload[1]
                if isinstance(rec, WorkerDied):
                    rec = {"scene_id": scene_id(index), "index": index, "split": scene_split(cfg, index),
                           "status": "failed", "error": str(rec)}
                records[rec["scene_id"]] = rec
                if rec["status"] == "complete":
                    done.append(rec["scene_id"])
                    n_events += int(rec.get("events", 0))
                else:
                    failed[rec["scene_id"]] = rec["error"]
                if on_record is not None:
                    on_record(rec)
                if bar is not None:
                    el = max(time.perf_counter() - started, 1e-9)
                    bar.set_postfix_str(f"{n_events / el / 1e6:.2f} Mev/s, {len(failed)} failed", refresh=False)
                    bar.update(1)
                if time.monotonic() - last_write > 2.0:
                    write_json_atomic(out / "manifest.json", snapshot())
                    last_write = time.monotonic()
    finally:
        if bar is not None:
            bar.close()
        # a scene renamed into place whose record never came back (Ctrl-C or a dying worker between the
        # rename and the end of its task): adopt it now, so that the manifest lists every complete file
        for index in todo:
            sid = scene_id(index)
            path = out / "scenes" / f"{sid}.h5"
            if records.get(sid, {}).get("status") != "complete" and path.exists():
                rec, _ = _adopt(path, cfg, index, None)
                if rec is not None:
                    records[sid] = rec
                    failed.pop(sid, None)
                    done.append(sid)
        history[-1]["finished"] = provenance()["created"]
        history[-1]["seconds"] = time.perf_counter() - started
        final = snapshot()
        write_json_atomic(out / "manifest.json", final)
        for partial in (out / "scenes").glob("*.partial*"):
            try:
                partial.unlink()
            except OSError:
                pass

    write_card(out, final, command=command)
    return GenerateReport(out, done, skipped, failed, time.perf_counter() - started, final, redone)


def _write_splits(cfg: GenerateConfig, out: Path, only: Sequence[str] | None = None) -> None:
    """Write the split files: all of them, or only the splits ``only`` names (a ``--split`` run)."""
    members: dict[str, list[str]] = {s: [] for s in SPLITS if only is None or s in only}
    for index in range(int(cfg.n)):
        sp = scene_split(cfg, index)
        if sp in members:
            members[sp].append(scene_id(index))
    write_splits(out, members)


def _progress(total: int, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="scene", desc="generate", dynamic_ncols=True)


def iter_expected_frames(cfg: GenerateConfig, indices: list[int]) -> Iterator[int]:
    """The planned frame count of each scene (drawing its scan only; nothing is rendered)."""
    camera = resolve_sensor(cfg.sensor)
    for index in indices:
        traj = draw_scan(cfg, scene_seeds(cfg.seed, index)["scan"])
        yield int(len(plan_render_times(traj, camera, max_px=cfg.max_px, min_rate_hz=cfg.min_rate_hz)))
