"""One scene of a generated dataset: scan -> panorama -> frames -> events -> scene file (:func:`make_scene`).

Also what decides scene content beyond the config (:func:`effective_defaults`, :func:`config_hash`), the
manifest record of a scene file (:func:`scene_record`) and the worker entry point (:func:`_task`). A worker
process keeps its scene source and renderer in a per-process cache, as it makes many scenes with them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.config import to_dict
from panoscan.dataset import scene_id
from panoscan.errors import PanoScanError
from panoscan.format import SceneWriter, file_sha256
from panoscan.geometry import coverage_mask, view_extent
from panoscan.pipeline.execution import check_interrupt
from panoscan.pipeline.generate_config import (
    GenerateConfig,
    draw_scan,
    resolve_sensor,
    scene_seeds,
    scene_split,
    simulator_config,
)
from renderers import create as create_renderer
from renderers.base import Renderer
from renderers.gt import gt_luma
from renderers.panorama import takes_visible_band
from renderers.sampling import plan_render_times
from renderers.sources import open_source
from simulator import EventSimulator, SimulatorConfig
from simulator.config import RandomizationRanges

__all__ = ["CONTENT_VERSION", "effective_defaults", "config_hash", "preflight", "VISIBLE_MARGIN", "make_scene",
           "frame_stride", "scene_record", "cpu_seconds"]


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


# --- per-process caches (a worker makes many scenes with one source and one renderer) -----------------
_CACHE: dict[str, Any] = {}


def _cached(key: str, make: Callable[[], Any]) -> Any:
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def cpu_seconds() -> float:
    """CPU seconds this process has used (all its threads) and its children that ended (user + system).

    Unlike wall time, other work on a busy machine leaves it about as it is: what a calibration measures.
    """
    total = time.process_time()
    try:
        import resource

        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        total += ru.ru_utime + ru.ru_stime
    except ImportError:  # pragma: no cover - no resource module (Windows): this process only
        pass
    return total


class _Stages:
    """Wall-clock seconds and CPU seconds (:func:`cpu_seconds`) per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._cpu0 = cpu_seconds()

    def add(self, name: str, t0: float) -> float:
        now, cpu = time.perf_counter(), cpu_seconds()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - t0
        self.cpu[name] = self.cpu.get(name, 0.0) + cpu - self._cpu0
        self._cpu0 = cpu
        return now


def _source(cfg: GenerateConfig) -> Any:
    """The config's scene source, opened once per process."""
    return _cached(f"source:{cfg.source}:{json.dumps(cfg.source_config, sort_keys=True)}",
                   lambda: open_source(cfg.source, **cfg.source_config))


def _renderer(cfg: GenerateConfig) -> Any:
    """The config's renderer, created once per process."""
    return _cached(f"renderer:{cfg.renderer}:{json.dumps(cfg.renderer_config, sort_keys=True)}",
                   lambda: create_renderer(cfg.renderer, **cfg.renderer_config))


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
    if not takes_visible_band(source):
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
    not a dataset scene, and its record also has ``cpu_timings``, the CPU seconds of each stage (those of
    the whole process: a dataset scene's, on a worker that may run others beside it, would not be its own). Memory is bounded by one chunk of frames and one panorama, whatever the scan length.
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
    if max_frames is not None:  # a calibration cut: --dry-run estimates from CPU time
        rec["cpu_timings"] = stages.cpu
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
    duration_us = traj.duration_us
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
