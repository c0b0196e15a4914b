"""The harness: run one method over a split of a dataset, score every scene, write the result files.

What runs, what is scored with which metric, what is skipped or scored again on a rerun, and the files a
run writes are specified in docs/BENCHMARK.md. The work is split in four rooms: :mod:`benchmark.config`
(:class:`BenchConfig`, the run's typed options), :mod:`benchmark.jobs` (one child process per scene),
:mod:`benchmark.scoring` (the metrics on one reconstruction, in the parent) and :mod:`benchmark.results`
(records, run keys, the summary); this module plans a run and drives them.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from benchmark.api import Method, check_requires
from benchmark.config import ALIGNMENTS, BenchConfig
from benchmark.jobs import Job, child_env, kill, launch, poll, reap
from benchmark.results import (
    RESULT_SCHEMA_VERSION,
    SUMMARY_SCHEMA_VERSION,
    RunResult,
    failure,
    method_key,
    now,
    run_key,
    summarize,
    write_json,
)
from benchmark.scoring import (
    DEFAULT_PANO_SHAPE,
    ContextCache,
    Scoring,
    metric_specs,
    rescore,
    scene_info,
    score_reconstruction,
    stored_npz,
)
from panoscan import registry
from panoscan.config import to_dict
from panoscan.dataset import SPLITS, Dataset, open_dataset, read_json, scene_checksums, verify_scene_files
from panoscan.errors import PanoScanError, UnknownNameError, did_you_mean
from panoscan.plugins import make_config
from panoscan.provenance import provenance

__all__ = ["run_benchmark", "run", "BenchConfig", "RunResult", "Dataset", "open_dataset", "scene_checksums",
           "run_key", "method_key", "metric_specs", "RESULT_SCHEMA_VERSION", "SUMMARY_SCHEMA_VERSION", "ALIGNMENTS",
           "DEFAULT_PANO_SHAPE", "score_reconstruction"]


def run_benchmark(method_name: str, data_dir: str | Path, split: str = "test", scene_ids: Sequence[str] | None = None,
                  method_args: Any = None, workers: int = 1, timeout_s: float | None = None,
                  out_dir: str | Path | None = None, metrics: Sequence[str] | None = None,
                  alignment: str = "none", *, label: str | None = None, threads: int | None = None,
                  scene_images: bool = True, progress: bool | Callable[[dict[str, Any]], None] = False,
                  rescore: bool = False, force: bool = False, complete_only: bool = False,
                  gauge: str = "trajectory") -> RunResult:
    """Run a registered method over a split, score it and write the result files.

    The keyword form of :func:`run`: the arguments are the fields of :class:`BenchConfig` (``data_dir`` is
    ``data``, ``out_dir`` is ``out``, default ``results``); ``progress`` is True for a tqdm bar on stderr, or
    a callable called with each scene's record. Which scenes run, are skipped or are scored again:
    docs/BENCHMARK.md.

    Raises:
        PanoScanError: bad arguments, a dataset that is not one, an unknown method, metric, split or
            scene, an empty split, a missing extra, chosen scenes missing from the dataset (unless
            ``complete_only``). Failures of the method on a scene are recorded, not raised.
    """
    cfg = BenchConfig(method=method_name, data=data_dir, split=split,
                      scene_ids=None if scene_ids is None else tuple(scene_ids), method_args=method_args,
                      workers=workers, timeout_s=timeout_s, out="results" if out_dir is None else out_dir,
                      metrics=None if metrics is None else tuple(metrics), alignment=alignment, gauge=gauge, label=label,
                      threads=threads, scene_images=scene_images, rescore=rescore, force=force,
                      complete_only=complete_only)
    return run(cfg, progress=progress)


def run(cfg: BenchConfig, progress: bool | Callable[[dict[str, Any]], None] = False) -> RunResult:
    """Run the benchmark ``cfg`` describes (see :func:`run_benchmark`)."""
    t_run = time.perf_counter()
    ds = open_dataset(cfg.data)
    split_ids = ds.split(cfg.split)
    if not split_ids:
        raise PanoScanError(f"split {cfg.split!r} of {ds.root} is empty ({ds.root / 'splits' / f'{cfg.split}.txt'} "
                            "lists no scenes)")
    ids = split_ids if cfg.scene_ids is None else _select_scenes(ds, cfg.split, split_ids, cfg.scene_ids)
    dataset_missing = ds.incomplete(split_ids)
    missing = [sid for sid in ids if sid in dataset_missing]
    if missing and (not cfg.complete_only or len(missing) == len(ids)):
        raise _refuse_incomplete(ds, cfg.split, ids, missing)
    ids = [sid for sid in ids if sid not in dataset_missing]
    cls, _cfg, method, ref = _build_method(cfg.method, cfg.method_args)
    check_requires(tuple(cls.requires or ()), f"method {cfg.method!r}")
    metric_objs, specs, unavailable = metric_specs(cfg.metrics)
    if cfg.alignment != "none":
        try:
            from benchmark.metrics.full_reference import align  # noqa: F401
        except ImportError as exc:
            raise PanoScanError(f"alignment {cfg.alignment!r} needs benchmark.metrics.full_reference.align: {exc}") \
                from None
    out_root = Path(cfg.out)
    ds = _results_dataset(out_root, ds)
    present = [sid for sid in split_ids if sid not in dataset_missing]
    checksums, corrupt = verify_scene_files(ds, present, out_root / ".cache" / ds.name / "checksums.json")
    ids = [sid for sid in ids if sid not in corrupt]  # a dataset error, never counted against the method
    r = _Run(cfg, ds, method, ref, specs, checksums, out_root,
             Scoring(metrics=metric_objs, alignment=cfg.alignment, explicit=cfg.metrics is not None,
                     contexts=ContextCache(out_root / ".cache" / ds.name),
                     mdir=out_root / ds.name / cfg.split / cfg.run_label, scenes_dir=out_root / ds.name / "_scenes",
                     scene_images=cfg.scene_images, gauge=cfg.gauge,
                     uses_gt_poses=bool(method.get("uses_gt_poses", False))))
    todo, to_rescore, replaced = r.plan(ids)
    r.execute(todo, to_rescore, progress, len(ids))
    included, stale, not_run = r.collect(split_ids, dataset_missing + sorted(corrupt))
    summary = summarize(r.base, included, r.records, specs, unavailable, r.prov, cfg.workers, cfg.timeout_s,
                        cfg.threads, time.perf_counter() - t_run, ref, metric_objs)
    summary.update({"split_scenes": len(split_ids), "not_run": not_run, "stale": stale,
                    "dataset_missing": dataset_missing, "dataset_corrupt": corrupt, "replaced": replaced,
                    "requested": ids})
    write_json(r.mdir / "summary.json", summary)
    return RunResult(summary=summary, summary_path=r.mdir / "summary.json", method_dir=r.mdir,
                     records={sid: r.records[sid] for sid in included})


class _Run:
    """The state of one run: what is planned, the records written so far, the scoring context."""

    def __init__(self, cfg: BenchConfig, ds: Dataset, method: dict[str, Any], ref: str,
                 specs: dict[str, Any], checksums: dict[str, str], out_root: Path, scoring: Scoring) -> None:
        self.cfg, self.ds, self.method, self.ref = cfg, ds, method, ref
        self.checksums, self.scoring = checksums, scoring
        # each scene's content digest (manifest.json's content_sha256, written by generate): an identical
        # regenerated scene has another file sha256 but the same content, so its stored results stand
        self.content = {sid: (ds.scene_record(sid) or {}).get("content_sha256") for sid in checksums}
        self.mdir = scoring.mdir
        self.mdir.joinpath("reconstructions").mkdir(parents=True, exist_ok=True)
        self.prov = provenance()
        self.key, self.mkey = run_key(method, cfg.alignment, specs, cfg.gauge), method_key(method)
        self.records: dict[str, dict[str, Any]] = {}
        self.base = {"schema_version": RESULT_SCHEMA_VERSION, "kind": "panoscan.result", "dataset": ds.name,
                     "data_dir": str(ds.root.resolve()), "dataset_identity": ds.identity(), "split": cfg.split,
                     "method": method, "label": cfg.run_label, "run_key": self.key, "method_key": self.mkey,
                     "alignment": cfg.alignment, "gauge": cfg.gauge, "metric_specs": specs}
        self._bar: Any = None
        self._notify: Callable[[dict[str, Any]], None] | None = None

    def plan(self, ids: list[str]) -> tuple[list[str], list[tuple[str, dict[str, Any]]], list[str]]:
        """(scenes to run, stored results to score again, scenes whose results were of another scene file).

        The scenes whose stored result stands are recorded as skipped.
        """
        todo: list[str] = []
        to_rescore: list[tuple[str, dict[str, Any]]] = []
        replaced: list[str] = []
        for sid in ids:
            rec = read_json(self.mdir / f"{sid}.json")
            if rec and not self.same_scene(sid, rec):
                replaced.append(sid)  # a result of another scene file (or of schema 2, which records none)
                todo.append(sid)
                continue
            ok = bool(rec) and rec.get("status") == "ok"
            if self.cfg.force or not ok:
                todo.append(sid)
            elif rec.get("run_key") == self.key and not rec.get("metric_errors") and not self.cfg.rescore:
                rec["skipped"] = True
                self.records[sid] = rec
            elif rec.get("method_key") == self.mkey and stored_npz(self.mdir, rec) is not None:
                to_rescore.append((sid, rec))
            else:
                todo.append(sid)
        return todo, to_rescore, replaced

    def same_scene(self, sid: str, rec: dict[str, Any]) -> bool:
        """Whether a stored result was made from this scene: same content digest, else same file sha256.

        Results before the content digest (and scenes whose manifest has none) compare file checksums.
        """
        if rec.get("scene_content_sha256") and self.content.get(sid):
            return rec["scene_content_sha256"] == self.content[sid]
        return rec.get("scene_sha256") == self.checksums[sid]

    def finish(self, sid: str, rec: dict[str, Any]) -> None:
        """Write a scene's record (with the run's common fields) and report it."""
        rec = {**self.base, "scene_id": sid, "scene_sha256": self.checksums[sid],
               "scene_content_sha256": self.content.get(sid), **rec,
               "provenance": {**self.prov, "created": now()}}
        write_json(self.mdir / f"{sid}.json", rec)
        self.records[sid] = rec
        if self._bar is not None:
            self._bar.update(1)
            if rec["status"] != "ok":
                self._bar.write(f"{sid}: {rec['status']}: {rec['error']['type']}: {rec['error']['message']}")
        if self._notify is not None:
            self._notify(rec)

    def _job(self, sid: str, work: Path) -> Job | None:
        """A job for the method's run on a scene, or None after recording why the scene cannot be run."""
        path = self.ds.scene_path(sid)
        if not path.is_file():
            self.finish(sid, failure("error", "MissingSceneFile", f"scene file {path} does not exist"))
            return None
        try:
            info = scene_info(sid, path, self.checksums[sid])
        except Exception as exc:
            self.finish(sid, failure("error", type(exc).__name__, f"{path}: cannot read the scene: {exc}"))
            return None
        return Job(info=info, work=work)

    def execute(self, todo: list[str], to_rescore: list[tuple[str, dict[str, Any]]],
                progress: bool | Callable[[dict[str, Any]], None], total: int) -> None:
        """Run the method on ``todo`` (``workers`` children at a time) and score stored results meanwhile."""
        cfg = self.cfg
        if progress is True:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=len(self.records), desc=f"bench {cfg.run_label}", unit="scene",
                             file=sys.stderr, dynamic_ncols=True)
        self._notify = progress if callable(progress) else None
        env = child_env(cfg.threads)
        to_rescore = list(to_rescore)
        with tempfile.TemporaryDirectory(prefix="panoscan-bench-") as tmp:
            work = Path(tmp)
            pending = [j for j in (self._job(sid, work) for sid in todo) if j is not None]
            running: list[Job] = []
            try:
                while pending or running or to_rescore:
                    while pending and len(running) < cfg.workers:
                        job = pending.pop(0)
                        launch(job, self.method, self.ref, env)
                        running.append(job)
                    done = [j for j in running if poll(j, cfg.timeout_s)]
                    if not done:
                        if to_rescore:  # score stored reconstructions while the methods run
                            sid, old = to_rescore.pop(0)
                            new = rescore(sid, old, self.ds.scene_path(sid), self.scoring, self.checksums[sid])
                            if new is None:  # the stored reconstruction is unusable: run the method
                                job = self._job(sid, work)
                                pending += [job] if job is not None else []
                            else:
                                self.finish(sid, new)
                        else:
                            time.sleep(0.02)
                        continue
                    for job in done:
                        running.remove(job)
                        self.finish(job.info.scene_id, reap(job, cfg.timeout_s, self.scoring))
            finally:
                for job in running:
                    kill(job)
                    if job.log:
                        job.log.close()
                if self._bar is not None:
                    self._bar.close()

    def collect(self, split_ids: list[str], dataset_missing: list[str]) -> tuple[list[str], list[str], list[str]]:
        """(scenes in the summary, stale ones, never run ones) of the whole split, not only this call's.

        The summary covers every scene of the split with a result of this run key on the same scene file.
        """
        stale, not_run = [], []
        for sid in split_ids:
            if sid in self.records or sid in dataset_missing:
                continue
            rec = read_json(self.mdir / f"{sid}.json")
            if rec is None:
                not_run.append(sid)
            elif rec.get("run_key") != self.key or not self.same_scene(sid, rec):
                stale.append(sid)
            else:
                rec["skipped"] = True
                self.records[sid] = rec
        return [sid for sid in split_ids if sid in self.records], stale, not_run


def _results_dataset(out_root: Path, ds: Dataset) -> Dataset:
    """``ds`` named as its results folder under ``out_root``: its own name, or ``name@<8 hex>`` of its folder.

    Two datasets of one name (two folders called ``tiny``) would otherwise share ``out_root/tiny`` and
    replace each other's per-scene results. The folder ``out_root/<name>/dataset.json`` records whose
    results it holds (the dataset's resolved folder); a dataset from another folder gets its own
    ``<name>@<hash of its folder>`` (the leaderboard shows it as another dataset).
    """
    import dataclasses
    import hashlib

    from panoscan.dataset import write_json_atomic

    here = str(ds.root.resolve())
    for name in (ds.name, f"{ds.name}@{hashlib.sha256(here.encode()).hexdigest()[:8]}"):
        folder = out_root / name
        owner = (read_json(folder / "dataset.json") or {}).get("data_dir")
        if owner is None:  # results of a panoscan before dataset.json: their summaries say whose they are
            owner = next((str(s.get("data_dir")) for s in map(read_json, sorted(folder.rglob("summary.json")))
                          if s and s.get("data_dir")), None) if folder.is_dir() else None
        if owner in (None, here):
            folder.mkdir(parents=True, exist_ok=True)
            write_json_atomic(folder / "dataset.json", {"name": name, "data_dir": here})
            return dataclasses.replace(ds, name=name)
    raise PanoScanError(f"{out_root / ds.name} and its @-hashed sibling hold results of other datasets named "
                        f"{ds.name!r}; give this one another --out or a `name` in its manifest.json")


def _build_method(method_name: str, method_args: Any) -> tuple[type, Any, dict[str, Any], str]:
    cls = registry.get("methods", method_name)
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        raise PanoScanError(f"method {method_name!r} ({registry.target('methods', method_name)}) is not a "
                            "benchmark.Method subclass")
    cfg = make_config(cls.Config, method_args)
    instance = cls(cfg)  # validates the configuration here, before any scene runs
    desc = instance.describe()
    desc["name"] = method_name
    desc["config"] = to_dict(cfg)
    return cls, cfg, desc, registry.target("methods", method_name)


def _select_scenes(ds: Dataset, split: str, split_ids: list[str], scene_ids: Sequence[str]) -> list[str]:
    """The requested scenes, checked against the split (naming another split's scene says which)."""
    ids = list(dict.fromkeys(str(s) for s in scene_ids))
    for sid in ids:
        if sid in split_ids:
            continue
        elsewhere = ""
        for other in SPLITS:
            if other != split and ds.has_split(other) and sid in ds.split(other):
                elsewhere = f"; it is in split {other!r} (use --split {other})"
                break
        hint = did_you_mean(sid, split_ids) if not elsewhere else ""
        shown = ", ".join(split_ids[:5]) + (f", ... ({len(split_ids)} in all)" if len(split_ids) > 5 else "")
        raise UnknownNameError(f"scene {sid!r} is not in split {split!r} of {ds.root}{elsewhere}{hint} "
                               f"(its scenes: {shown}; see {ds.root / 'splits' / f'{split}.txt'})")
    return ids


def _refuse_incomplete(ds: Dataset, split: str, ids: list[str], missing: list[str]) -> PanoScanError:
    """The error for chosen scenes that the dataset lacks (an interrupted or failed generate)."""
    shown = ", ".join(missing[:5]) + (f", ... ({len(missing)} in all)" if len(missing) > 5 else "")
    cmd = ds.last_command()
    again = f"rerun `{cmd}`" if cmd else "rerun the `panoscan generate` command that made it"
    n_ok = len(ids) - len(missing)
    only = (f", or pass --complete-only to bench only the {n_ok} complete "
            f"scene{'s' if n_ok != 1 else ''}" if n_ok else "")
    return PanoScanError(f"{ds.root} is incomplete: {len(missing)} of the {len(ids)} chosen scenes of split "
                         f"{split!r} are not complete (no scene file, or not 'complete' in manifest.json: "
                         f"{shown}); {again} to finish the dataset (it resumes){only}")
