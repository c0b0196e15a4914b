"""Result records, run keys and the summary of a run (docs/BENCHMARK.md "Results")."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan import registry
from panoscan.dataset import write_text_atomic
from panoscan.provenance import utc_now

__all__ = ["RESULT_SCHEMA_VERSION", "SUMMARY_SCHEMA_VERSION", "RunResult", "run_key", "method_key", "write_json",
           "failure", "now", "stats", "summarize"]

#: 2: the split is in the path, method_key and reconstruction.npz recorded, the summary covers the split.
#: 3: scene_sha256 and dataset_identity recorded (results of another scene file are not reused),
#: metric_undefined (NaN with its reason) apart from metric_errors; the summary lists dataset_missing.
RESULT_SCHEMA_VERSION = 3
SUMMARY_SCHEMA_VERSION = 3


def _key(fields: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def _method_fields(method: dict[str, Any]) -> dict[str, Any]:
    """Name, version and config; a checkpoint field enters by its file's sha256 (``Method.describe``), not its path."""
    config = method["config"]
    ck = method.get("checkpoint")
    if isinstance(ck, dict) and ck.get("sha256") and isinstance(config, dict) and ck.get("field") in config:
        config = {**config, ck["field"]: f"sha256:{ck['sha256']}"}
    return {"method": method["name"], "version": method["version"], "config": config}


def run_key(method: dict[str, Any], alignment: str, specs: Mapping[str, Mapping[str, Any]],
            gauge: str = "trajectory") -> str:
    """The rerun key: a hash of method name, version, configuration, alignment, gauge and metric set.

    ``specs`` are the metrics' (:func:`metric_specs`); a metric whose ``version`` is not "1" enters as
    ``name@version``, so a changed metric makes stored results score again.
    """
    names = [n if str(spec.get("version", "1")) == "1" else f"{n}@{spec['version']}" for n, spec in specs.items()]
    return _key({**_method_fields(method), "alignment": alignment, "gauge": gauge, "metrics": sorted(names)})


def method_key(method: dict[str, Any]) -> str:
    """The key of a method's output: a hash of its name, version and configuration (not of the scoring)."""
    return _key(_method_fields(method))


@dataclass
class RunResult:
    """What :func:`run_benchmark` returns: the summary (as written) and where the files are."""

    summary: dict[str, Any]
    summary_path: Path
    method_dir: Path
    records: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def failures(self) -> list[dict[str, Any]]:
        """The failed scenes (status ``error`` or ``timeout``) with their errors."""
        return list(self.summary["failures"])

    @property
    def ok(self) -> bool:
        """True when every scene was reconstructed."""
        return not self.summary["failures"]


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write a result file atomically (indent 2; NaN refused: undefined values are stored as null)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(data, indent=2, default=str, allow_nan=False), tmp_suffix=".partial")


def now() -> str:
    """The time stamp of a record (``SOURCE_DATE_EPOCH`` when set: :func:`panoscan.provenance.utc_now`)."""
    return utc_now()


def failure(status: str, kind: str, message: str, traceback: str = "", **extra: Any) -> dict[str, Any]:
    """A failed scene's record: its status and error (type, message, traceback tail), no metrics."""
    return {"status": status, "error": {"type": kind, "message": message, "traceback": traceback},
            "metrics": {}, "metric_errors": {}, **extra}


def _num(v: float) -> float | str:
    """A float as JSON holds it: +-inf as the string "inf" / "-inf" (which float() reads back)."""
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def stats(values: list[float]) -> dict[str, Any]:
    """Mean, std, min, max and count of some values (None without values); finite-aware.

    Infinite values (PSNR of a perfect reconstruction) are counted in ``n`` and ``n_inf`` and seen in
    ``min``/``max``, but the mean and std are over the finite values only (an inf would swamp every other
    scene); when every value is infinite the mean is that infinity and the std 0.
    """
    if not values:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0, "n_inf": 0}
    a = np.asarray(values, dtype=np.float64)
    fin = a[np.isfinite(a)]
    mean, std = (float(fin.mean()), float(fin.std())) if fin.size else (float(a[0]), 0.0)
    return {"mean": _num(mean), "std": std, "min": _num(float(a.min())), "max": _num(float(a.max())),
            "n": int(a.size), "n_inf": int(a.size - fin.size)}


def summarize(base: dict[str, Any], ids: list[str], records: dict[str, dict[str, Any]], specs: dict[str, Any],
              unavailable: dict[str, str], prov: dict[str, Any], workers: int, timeout_s: float | None,
              threads: int | None, wall: float, ref: str, metric_objs: dict[str, Any]) -> dict[str, Any]:
    """The summary of a run: counts, per-metric aggregates, timings, failures, per-scene entries, plugins."""
    per_scene: dict[str, Any] = {}
    failures = []
    counts = {"total": len(ids), "ok": 0, "error": 0, "timeout": 0, "skipped": 0, "rescored": 0}
    vals: dict[str, list[float]] = {m: [] for m in specs}
    missing: dict[str, int] = {m: 0 for m in specs}
    n_undefined: dict[str, int] = {m: 0 for m in specs}
    metric_failures: dict[str, dict[str, Any]] = {}
    metric_undefined: dict[str, dict[str, Any]] = {}
    stage_vals: dict[str, list[float]] = {}
    timing_vals: dict[str, list[float]] = {"setup_s": [], "end_to_end_s": [], "event_io_s": []}
    mem: list[float] = []
    for sid in ids:
        rec = records.get(sid)
        if rec is None:  # cannot happen unless interrupted; keep the count honest
            rec = failure("error", "NotRun", "the scene was not run")
        status = rec.get("status", "error")
        counts[status] = counts.get(status, 0) + 1
        counts["skipped"] += int(bool(rec.get("skipped")))
        counts["rescored"] += int(bool(rec.get("rescored")) and not rec.get("skipped"))
        tim = rec.get("timings", {}) or {}
        per_scene[sid] = {"status": status, "scene_sha256": rec.get("scene_sha256"), "metrics": rec.get("metrics", {}),
                          "metric_errors": rec.get("metric_errors", {}),
                          "metric_undefined": rec.get("metric_undefined", {}),
                          "timings": tim, "peak_memory_mb": rec.get("peak_memory_mb"),
                          "reconstruction": rec.get("reconstruction"), "skipped": bool(rec.get("skipped")),
                          "poses": (rec.get("scene") or {}).get("poses"), "gauge": rec.get("gauge")}
        if status != "ok":
            err = rec.get("error") or {}
            failures.append({"scene_id": sid, "status": status, "type": err.get("type"),
                             "message": err.get("message")})
            continue
        for m, msg in (rec.get("metric_errors") or {}).items():
            entry = metric_failures.setdefault(m, {"n": 0, "scene_id": sid, "message": msg})
            entry["n"] += 1
        undefined = rec.get("metric_undefined") or {}
        for m, msg in undefined.items():
            entry = metric_undefined.setdefault(m, {"n": 0, "scene_id": sid, "message": msg})
            entry["n"] += 1
        for m in specs:
            v = (rec.get("metrics") or {}).get(m)
            if v is None:
                if m in undefined:
                    n_undefined[m] += 1
                elif m in (rec.get("metrics") or {}):
                    missing[m] += 1
            else:
                vals[m].append(float(v))
        for k in timing_vals:
            if tim.get(k) is not None:
                timing_vals[k].append(float(tim[k]))
        for k, v in (tim.get("stages") or {}).items():
            stage_vals.setdefault(k, []).append(float(v))
        if rec.get("peak_memory_mb") is not None:
            mem.append(float(rec["peak_memory_mb"]))
    aggregate = {m: {**stats(vals[m]), "n_failed": missing[m], "n_undefined": n_undefined[m]} for m in specs}
    timing = {k: stats(v) for k, v in timing_vals.items()}
    timing["stages"] = {k: stats(v) for k, v in sorted(stage_vals.items())}
    timing["peak_memory_mb"] = stats(mem)
    return {**{k: v for k, v in base.items() if k != "kind"}, "kind": "panoscan.summary",
            "schema_version": SUMMARY_SCHEMA_VERSION, "scenes": ids, "counts": counts,
            "aggregate": aggregate, "timing": timing, "failures": failures, "metric_failures": metric_failures,
            "metric_undefined": metric_undefined,
            "per_scene": per_scene, "metrics_unavailable": unavailable,
            "run": {"workers": workers, "timeout_s": timeout_s, "threads": threads, "wall_s": wall},
            "plugins": {"method": {"name": base["method"]["name"], "target": ref,
                                   "version": base["method"]["version"]},
                        "metrics": {m: registry.target("metrics", m) for m in metric_objs}},
            "provenance": prov}
