"""Reading result files: ``summary.json`` of each run and, where they add detail, the per-scene JSONs.

The leaderboard imports no metric code: everything it needs (each metric's kind, direction, range and
unit, whether a method used ground-truth poses, the split's scenes, the sha256 of each scene file scored)
is recorded in the summaries by the harness. Runs of one (dataset, split, alignment) that scored different
files for the same scene (the dataset was regenerated between them) are refused: they cannot share a table.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from panoscan.errors import PanoScanError

__all__ = ["Run", "load_runs", "check_same_scene_files", "check_same_metric_versions", "SUPPORTED_SCHEMA"]

#: The newest summary schema this leaderboard reads (2: RESULTS/<dataset>/<split>/<label>/; 3: scene
#: checksums, the dataset's identity, undefined metrics and the scenes missing from the dataset recorded).
SUPPORTED_SCHEMA = 3


@dataclass
class Run:
    """One method's run on one split of a dataset, as read from its ``summary.json``.

    Attributes:
        dataset: the dataset's name.
        label: the row name (the method's name unless the run was labelled).
        split: the split the run scored (``?`` when an old summary does not say).
        alignment: the alignment before full-reference metrics (``none`` when an old summary does not say).
        method: the method record (name, version, config, uses_gt_poses, requires).
        specs: metric name -> {kind, higher_is_better, range, unit}.
        scenes: scene ids of the run, in order.
        per_scene: scene id -> {status, metrics, timings, peak_memory_mb, reconstruction, error}.
        dir: the run's folder (reconstructions/ is inside, the dataset's _scenes/ two levels up).
        summary: the raw summary.
    """

    dataset: str
    label: str
    split: str
    alignment: str
    method: dict[str, Any]
    specs: dict[str, dict[str, Any]]
    scenes: list[str]
    per_scene: dict[str, dict[str, Any]]
    dir: Path
    summary: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def group(self) -> tuple[str, str, str]:
        """``(dataset, split, alignment)``: only runs of one group share a table."""
        return self.dataset, self.split, self.alignment

    @property
    def uses_gt_poses(self) -> bool:
        """Whether the method read ground-truth poses (its rows are marked)."""
        return bool(self.method.get("uses_gt_poses", False))

    @property
    def split_ids(self) -> list[str]:
        """Every scene of the split as the run saw it: scored, never run, stale or missing from the dataset.

        Summaries before ``split_scenes`` was recorded say only which scenes they scored.
        """
        s = self.summary
        ids = list(self.scenes)
        for key in ("not_run", "stale", "dataset_missing", "dataset_corrupt"):
            ids += [str(i) for i in (s.get(key) or []) if str(i) not in ids]
        return ids

    @property
    def dataset_missing(self) -> list[str]:
        """Scenes of the split that were not complete in the dataset when the run was made."""
        return [str(i) for i in (self.summary.get("dataset_missing") or [])]

    @property
    def dataset_corrupt(self) -> list[str]:
        """Scenes whose file failed its manifest checksum when the run was made (a dataset error, not run)."""
        return sorted(str(i) for i in (self.summary.get("dataset_corrupt") or {}))

    def scene_sha256(self, scene_id: str) -> str | None:
        """The sha256 of the scene file the run scored (None for results that record none: schema 2)."""
        v = (self.per_scene.get(scene_id) or {}).get("scene_sha256")
        return str(v) if v else None

    def status_counts(self) -> dict[str, int]:
        """Scenes per status (ok, error, timeout)."""
        out = {"ok": 0, "error": 0, "timeout": 0}
        for rec in self.per_scene.values():
            out[rec.get("status", "error")] = out.get(rec.get("status", "error"), 0) + 1
        return out

    def values(self, metric: str) -> list[float]:
        """The metric's values over the successful scenes that have one."""
        out = []
        for rec in self.per_scene.values():
            v = (rec.get("metrics") or {}).get(metric)
            if rec.get("status") == "ok" and v is not None:
                out.append(float(v))
        return out

    def status(self, scene_id: str) -> str:
        """The scene's status in this run: ``ok``, ``error``, ``timeout``, or ``missing`` (not in the run)."""
        rec = self.per_scene.get(scene_id)
        return "missing" if rec is None else str(rec.get("status", "error"))

    def image(self, scene_id: str) -> Path | None:
        """The stored 8-bit reconstruction of a scene of this run that succeeded, when the file exists.

        Scenes that failed or are not in the run have none, even when an older file lies in the folder.
        """
        rec = self.per_scene.get(scene_id) or {}
        rel = (rec.get("reconstruction") or {}).get("luma")
        if rec.get("status") != "ok" or not rel:
            return None
        path = self.dir / rel
        return path if path.is_file() else None

    @property
    def scenes_dir(self) -> Path:
        """The dataset's shared folder of per-scene images (ground truth, event image)."""
        if int(self.summary.get("schema_version") or 1) >= 2:
            return self.dir.parent.parent / "_scenes"  # RESULTS/<dataset>/<split>/<label>
        return self.dir.parent / "_scenes"  # schema 1: RESULTS/<dataset>/<label>


def _find_summaries(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise PanoScanError(f"results path {path} does not exist")
    found = sorted(p for p in path.rglob("summary.json")
                   if not any(part.startswith(("_", ".")) for part in p.relative_to(path).parts[:-1]))
    if not found:
        raise PanoScanError(f"{path}: no summary.json found (expected RESULTS/<dataset>/<split>/<label>/"
                            "summary.json written by `panoscan bench`)")
    return found


def _read(path: Path) -> Run:
    try:
        s = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PanoScanError(f"{path}: not a readable summary ({exc})") from None
    if not isinstance(s, dict) or s.get("kind") != "panoscan.summary":
        raise PanoScanError(f"{path}: not a PanoScan summary (kind {s.get('kind') if isinstance(s, dict) else None!r}"
                            ", expected 'panoscan.summary')")
    version = s.get("schema_version")
    if not isinstance(version, int) or version > SUPPORTED_SCHEMA:
        raise PanoScanError(f"{path}: summary schema version {version!r}; this leaderboard reads <= "
                            f"{SUPPORTED_SCHEMA} (upgrade panoscan)")
    for key in ("dataset", "method", "metric_specs", "scenes", "per_scene"):
        if key not in s:
            raise PanoScanError(f"{path}: summary lacks the field {key!r}")
    per_scene = {sid: dict(rec) for sid, rec in s["per_scene"].items()}
    for sid, rec in per_scene.items():  # error details live in the per-scene files
        if rec.get("status") != "ok" and "error" not in rec:
            detail = path.parent / f"{sid}.json"
            try:
                rec["error"] = json.loads(detail.read_text()).get("error")
            except (OSError, json.JSONDecodeError):
                rec["error"] = next((f for f in s.get("failures", []) if f.get("scene_id") == sid), None)
    label = str(s.get("label") or s["method"].get("name"))
    return Run(dataset=str(s["dataset"]), label=label, split=str(s.get("split") or "?"),
               alignment=str(s.get("alignment") or "none"), method=dict(s["method"]),
               specs=dict(s["metric_specs"]), scenes=list(s["scenes"]), per_scene=per_scene, dir=path.parent,
               summary=s)


def load_runs(paths: list[str | Path] | tuple[str | Path, ...]) -> list[Run]:
    """Every run under the given paths (results roots, dataset or method folders, or summary files).

    Raises:
        PanoScanError: a path holds no summary, a summary is unreadable or newer than supported, or two
            summaries claim the same dataset, split, alignment and label.
    """
    if not paths:
        raise PanoScanError("no results path given")
    runs: dict[tuple[str, str, str, str], Run] = {}
    for p in paths:
        for sp in _find_summaries(Path(p)):
            run = _read(sp)
            key = (*run.group, run.label)
            if key in runs and runs[key].dir.resolve() != run.dir.resolve():
                raise PanoScanError(f"two runs of {run.label!r} on {run.dataset!r}, split {run.split!r}, alignment "
                                    f"{run.alignment!r}: {runs[key].dir} and {run.dir} (give one of them)")
            runs[key] = run
    out = sorted(runs.values(), key=lambda r: (*r.group, r.label))
    check_same_scene_files(out)
    check_same_metric_versions(out)
    return out


def _disagreement(runs: list[Run], values: Callable[[Run], Iterable[tuple[str, str | None]]]
                  ) -> tuple[Run, Run, str, str, str] | None:
    """The first two runs of one group whose ``values`` differ for the same name, or None when all agree.

    Returns (first run, second run, name, first value, second value); a None value takes no part.
    """
    seen: dict[tuple[str, ...], tuple[str, Run]] = {}
    for run in runs:
        for name, value in values(run):
            if value is None:
                continue
            key = (*run.group, name)
            if key not in seen:
                seen[key] = (value, run)
            elif seen[key][0] != value:
                return seen[key][1], run, name, seen[key][0], value
    return None


def check_same_metric_versions(runs: list[Run]) -> None:
    """Refuse runs of one (dataset, split, alignment) scored by different versions of the same metric.

    Raises:
        PanoScanError: naming both runs, the metric and the two versions.
    """
    bad = _disagreement(runs, lambda run: ((n, str((sp or {}).get("version", "1"))) for n, sp in run.specs.items()))
    if bad is not None:
        other, run, name, v0, v1 = bad
        raise PanoScanError(
            f"runs {other.label!r} ({other.dir}) and {run.label!r} ({run.dir}) scored {name!r} with "
            f"different versions of it ({v0} and {v1}), so their values do not compare; "
            f"rerun `panoscan bench` for the older run (it scores its stored reconstructions again)")


def check_same_scene_files(runs: list[Run]) -> None:
    """Refuse runs of one (dataset, split, alignment) that scored different files for the same scene.

    Raises:
        PanoScanError: naming both runs, the scene and the two checksums.
    """
    bad = _disagreement(runs, lambda run: ((sid, run.scene_sha256(sid)) for sid in run.per_scene))
    if bad is not None:
        other, run, sid, sha0, sha1 = bad
        raise PanoScanError(
            f"runs {other.label!r} ({other.dir}) and {run.label!r} ({run.dir}) of {run.dataset!r}, split "
            f"{run.split!r} scored different files for scene {sid!r} (sha256 {sha0[:12]}... and "
            f"{sha1[:12]}...): the dataset was regenerated or replaced between them, so they cannot share "
            "a table; rerun `panoscan bench` for the older run on the current dataset, or keep their "
            "results in separate folders")