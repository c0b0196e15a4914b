"""``panoscan generate``: scene -> scan -> frames -> events -> scene file, for a whole dataset.

Every scene is a pure function of the dataset config and its index: its seeds come from
``SeedSequence(seed, spawn_key=(index,))``, so scene k is reproducible alone and the same on one worker,
a pool or a Dask cluster. Scene files are written under a temporary name and renamed when complete; the
manifest lists completed scenes with their checksums, so rerunning the same command resumes.

This module is the dataset level (resume, the run loop, the manifest); a scene is made by
:mod:`panoscan.pipeline.generate_scene` from a :mod:`panoscan.pipeline.generate_config` config, and the disk
and time estimates are :mod:`panoscan.pipeline.generate_estimate`'s. The names of those modules that callers
use are re-exported here.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.config import to_dict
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
from panoscan.format import Scene, file_sha256, validate
from panoscan.pipeline.dataset_card import write_card
from panoscan.pipeline.execution import Executor, WorkerDied, interruptible, run_tasks
from panoscan.pipeline.generate_config import (
    PRESETS,
    GenerateConfig,
    draw_scan,
    preset_config,
    resolve_sensor,
    scene_seeds,
    scene_split,
    simulator_config,
)
from panoscan.pipeline.generate_estimate import (
    DiskEstimate,
    check_disk,
    disk_estimate,
    format_bytes,
    iter_expected_frames,
)
from panoscan.pipeline.generate_scene import (
    CONTENT_VERSION,
    VISIBLE_MARGIN,
    _task,
    _thresholds,
    config_hash,
    effective_defaults,
    frame_stride,
    make_scene,
    preflight,
    scene_record,
)
from panoscan.provenance import provenance

__all__ = [
    "MANIFEST_SCHEMA_VERSION", "SPLITS", "GenerateConfig", "PRESETS", "preset_config", "scene_id",
    "scene_split", "scene_seeds", "resolve_sensor", "make_scene", "generate", "GenerateReport",
    "load_manifest", "last_command", "config_hash", "pending_indices", "scene_record", "draw_scan",
    "CONTENT_VERSION", "VISIBLE_MARGIN", "effective_defaults", "frame_stride", "iter_expected_frames", "preflight",
    "simulator_config",
]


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
    return _pending(cfg, out, _resumable_manifest(cfg, out))


def _pending(cfg: GenerateConfig, out: Path, manifest: dict[str, Any] | None,
             splits: Sequence[str] | None = None) -> list[int]:
    """:func:`pending_indices` for a manifest already read, of the splits ``splits`` only (None: all)."""
    recs = (manifest or {}).get("scenes", {})
    return [i for i in range(int(cfg.n)) if (splits is None or scene_split(cfg, i) in splits)
            and (recs.get(scene_id(i), {}).get("status") != "complete"
                 or not (out / "scenes" / f"{scene_id(i)}.h5").is_file())]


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


def _splits_after(splits: Sequence[str] | None, manifest: dict[str, Any] | None
                  ) -> tuple[list[str] | None, list[str] | None]:
    """The splits this run makes and those the folder holds after it (None: all), checking the names.

    A full run now or before (which records no ``splits_generated``) leaves all splits.
    """
    chosen = None if splits is None else sorted(set(splits))
    for sp in chosen or ():
        if sp not in SPLITS:
            raise unknown_name("split", sp, SPLITS)
    if chosen is None or (manifest is not None and "splits_generated" not in manifest):
        generated = None
    else:
        generated = sorted(set((manifest or {}).get("splits_generated") or []) | set(chosen))
    return chosen, generated


def _plan_scenes(cfg: GenerateConfig, out: Path, records: dict[str, Any], chosen: list[str] | None
                 ) -> tuple[list[int], list[str], dict[str, str]]:
    """Sort the chosen splits' scenes into kept (valid files, adopted into ``records``) and to make.

    A file that fails its checks, or a record listed complete without its file, is dropped (and the file
    removed) and its reason kept; records beyond a smaller ``cfg.n`` are dropped from ``records``.

    Returns:
        The indices to make, the ids kept, and id -> why it is redone.
    """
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
    return todo, skipped, redone


def _manifest_of(cfg: GenerateConfig, chash: str, records: dict[str, Any], created: Any,
                 history: list[dict[str, Any]], generated: list[str] | None, preset: str | None
                 ) -> dict[str, Any]:
    """The manifest as the run stands now (written at the start, every few seconds and at the end)."""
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


def _adopt_orphans(cfg: GenerateConfig, out: Path, todo: Sequence[int], records: dict[str, Any],
                   failed: dict[str, str], done: list[str]) -> None:
    """Adopt the scenes renamed into place whose record never came back, so the manifest lists every file.

    That happens on Ctrl-C or a dying worker between the rename and the end of its task.
    """
    for index in todo:
        sid = scene_id(index)
        path = out / "scenes" / f"{sid}.h5"
        if records.get(sid, {}).get("status") != "complete" and path.exists():
            rec, _ = _adopt(path, cfg, index, None)
            if rec is not None:
                records[sid] = rec
                failed.pop(sid, None)
                done.append(sid)


def _remove_partials(out: Path) -> None:
    """Remove the partial scene files a stopped run left (best effort: one that will not go is left)."""
    for partial in (out / "scenes").glob("*.partial*"):
        try:
            partial.unlink()
        except OSError:
            pass


def _prepare_folder(cfg: GenerateConfig, out: Path, manifest: dict[str, Any] | None,
                    chosen: list[str] | None, force: bool,
                    on_start: Callable[[DiskEstimate], None] | None) -> DiskEstimate:
    """Check the config and the free disk, then make the folder's subfolders and clear stale partials.

    Every check comes before anything is written; ``on_start`` hears the estimate between the two.

    Returns:
        The run's disk estimate (for the progress bar's projection).
    """
    preflight(cfg)
    disk = disk_estimate(cfg, _pending(cfg, out, manifest, chosen), (manifest or {}).get("scenes"))
    check_disk(disk, out, force=force)
    if on_start is not None:
        on_start(disk)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "splits").mkdir(exist_ok=True)
    for partial in (out / "scenes").glob("*.partial*"):
        partial.unlink()
    return disk


def _task_record(cfg: GenerateConfig, index: int, rec: Any) -> dict[str, Any]:
    """A task's record; a :class:`WorkerDied` becomes the scene's failed record, so it is listed."""
    if isinstance(rec, WorkerDied):
        rec = {"scene_id": scene_id(index), "index": index, "split": scene_split(cfg, index),
               "status": "failed", "error": str(rec)}
    return rec


def _advance(bar: Any, started: float, n_events: int, disk_bar: _DiskProgress, n_failed: int) -> None:
    """Step the progress bar by one scene, showing the event rate, the bytes and the failures so far."""
    el = max(time.perf_counter() - started, 1e-9)
    bar.set_postfix_str(f"{n_events / el / 1e6:.2f} Mev/s, {disk_bar.text()}, {n_failed} failed", refresh=False)
    bar.update(1)


def generate(cfg: GenerateConfig, out_dir: str | os.PathLike[str], *, executor: Any = None,
             progress: bool = True, command: str | None = None,
             on_record: Callable[[dict[str, Any]], None] | None = None, splits: Sequence[str] | None = None,
             preset: str | None = None, force: bool = False,
             on_start: Callable[[DiskEstimate], None] | None = None) -> GenerateReport:
    """Generate (or resume) the dataset described by ``cfg`` into ``out_dir``.

    Complete scenes with valid checksums are kept; partial files are removed and redone; a scene that
    fails is recorded in the manifest with its error, and the others go on.

    ``splits`` (e.g. ``["test"]``) makes only those splits' scenes of the full configuration: each is
    byte-identical to the same scene of a full run (same config, same seeds; with ``SOURCE_DATE_EPOCH`` set
    the dates too), and only those splits' files are written. The manifest records ``splits_generated``
    (absent: all); a later run with other splits, or none (all), adds the rest. ``preset`` (the name the
    config came from) is recorded in the manifest for provenance.

    Before anything is written, the disk the scenes to make need (:func:`panoscan.pipeline.generate_estimate.
    disk_estimate`: the mean size of the folder's complete scenes, else an analytic size from the config's
    sensor and planned frames) is checked against the free space of ``out_dir``'s filesystem; ``force`` skips
    that check. ``on_start`` is called with that estimate once every check has passed, before anything is
    written (the CLI prints its first line there). The progress bar shows the bytes written and the run's
    projected total.

    Raises:
        PanoScanError: ``out_dir`` cannot take ``cfg`` (a file, another config, another kind of folder), an
            unknown split or part name, or the estimate exceeds the free space (unless ``force``).
    """
    executor = executor or Executor()
    out = Path(out_dir)
    manifest = _resumable_manifest(cfg, out)
    chosen, generated = _splits_after(splits, manifest)
    preset = preset or (manifest or {}).get("preset")
    chash = config_hash(cfg)
    disk = _prepare_folder(cfg, out, manifest, chosen, force, on_start)
    records: dict[str, Any] = dict((manifest or {}).get("scenes", {}))
    todo, skipped, redone = _plan_scenes(cfg, out, records, chosen)
    started = time.perf_counter()
    created = (manifest or {}).get("created") or provenance()["created"]
    history = list((manifest or {}).get("runs", []))
    history.append({"command": command, "started": provenance()["created"], "todo": len(todo),
                    "executor": {"workers": executor.workers, "scheduler": executor.scheduler}})
    snapshot = functools.partial(_manifest_of, cfg, chash, records, created, history, generated, preset)
    _write_splits(cfg, out, generated)
    write_json_atomic(out / "manifest.json", snapshot())
    done: list[str] = []
    failed: dict[str, str] = {}
    bar = _progress(len(todo), progress)
    last_write = time.monotonic()
    n_events = 0
    disk_bar = _DiskProgress(len(todo), disk)
    if bar is not None:
        bar.set_postfix_str(disk_bar.text(), refresh=False)
    payloads = [(to_dict(cfg), i, str(out)) for i in todo]
    try:
        with interruptible():  # Ctrl-C stops at the next chunk even if its first raise is lost
            for payload, rec in run_tasks(_task, payloads, executor):
                rec = _task_record(cfg, payload[1], rec)
                records[rec["scene_id"]] = rec
                disk_bar.add(rec)
                if rec["status"] == "complete":
                    done.append(rec["scene_id"])
                    n_events += int(rec.get("events", 0))
                else:
                    failed[rec["scene_id"]] = rec["error"]
                if on_record is not None:
                    on_record(rec)
                if bar is not None:
                    _advance(bar, started, n_events, disk_bar, len(failed))
                if time.monotonic() - last_write > 2.0:
                    write_json_atomic(out / "manifest.json", snapshot())
                    last_write = time.monotonic()
    finally:
        if bar is not None:
            bar.close()
        _adopt_orphans(cfg, out, todo, records, failed, done)
        history[-1]["finished"] = provenance()["created"]
        history[-1]["seconds"] = time.perf_counter() - started
        final = snapshot()
        write_json_atomic(out / "manifest.json", final)
        _remove_partials(out)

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


class _DiskProgress:
    """The bytes a run has written and its projected total, for the progress bar.

    The projection is the bytes written plus the scenes left at the mean size of those written (before the
    first one, at the run's disk estimate).
    """

    def __init__(self, todo: int, estimate: DiskEstimate) -> None:
        self.todo, self.estimate = todo, estimate
        self.seen = self.complete = 0
        self.written = 0.0

    def add(self, rec: dict[str, Any]) -> None:
        """Count one finished task's record (a complete scene's bytes; a failed one wrote nothing kept)."""
        self.seen += 1
        if rec.get("status") == "complete":
            self.complete += 1
            self.written += float(rec.get("bytes", 0))

    def projected(self) -> float:
        """The bytes the run will have written at its end."""
        per = self.written / self.complete if self.complete else self.estimate.per_scene
        return self.written + per * max(self.todo - self.seen, 0)

    def text(self) -> str:
        """E.g. ``1.20 GB of ~3.66 TB``."""
        return f"{format_bytes(self.written)} of ~{format_bytes(self.projected())}"


def _progress(total: int, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="scene", desc="generate", dynamic_ncols=True)
