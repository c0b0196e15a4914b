"""The harness: run one method over a split of a dataset, score every scene, write the result files.

For each scene the method runs in its own child process (:mod:`benchmark._worker`), ``workers`` at a time,
so that a time-out can kill it and its peak memory is its own (``VmHWM`` of the child's /proc status: the
peak resident set since it started; ``ru_maxrss`` is carried across ``execve`` on Linux, so it would report
the parent's size). The parent scores the returned panorama with every applicable metric of the registry, chosen by the
metric's declared ``kind``, never by its name:

- ``full_reference``: when the scene has a ground-truth panorama; on the luma after the chosen alignment,
  within the ground-truth mask AND the method's validity mask;
- ``reference_free``: when the scene is a real capture (root attribute ``real`` true, or source kind
  ``real``), or on every scene when the metric is named explicitly in ``metrics``; they get the scene's
  :class:`benchmark.metrics.reference_free.EventContext` (built once per scene);
- ``trajectory``: when the method returns a trajectory and the scene has ground-truth poses.

Scoring runs in the parent, one scene at a time, while the other scenes' methods keep running; it is
timed apart (``scoring_s``) and counts neither in the method's time nor in its memory.

A method that raises, returns a malformed reconstruction, crashes or runs past the time-out is recorded
with its error (type, message, traceback tail) and the run goes on. A metric that raises or returns a
non-finite value is recorded as missing with its error, never averaged in silently.

Results (docs/FORMAT.md "Benchmark results"; the split is part of the path, so runs on different splits never mix)::

    OUT/<dataset>/<split>/<label>/<scene_id>.json           one per scene (see RESULT_SCHEMA_VERSION)
    OUT/<dataset>/<split>/<label>/summary.json              metric specs, aggregates, failures
    OUT/<dataset>/<split>/<label>/reconstructions/<id>.npz  full-precision luma, mask, trajectory
    OUT/<dataset>/<split>/<label>/reconstructions/<id>.png  8-bit luma (+ <id>.mask.png when the mask is partial)
    OUT/<dataset>/_scenes/<id>/{gt,events}.png              ground truth and event image, once per scene file
    OUT/<dataset>/_scenes/<id>/scene.json                   the scene file's sha256 those images were made from
    OUT/.cache/<dataset>/<id>-HxW.npz                        reference-free event contexts (a cache: deletable)
    OUT/.cache/<dataset>/checksums.json                      sha256 of scene files the manifest lists none for

``<label>`` is the method's name, with ``@<alignment>`` appended when the alignment is not ``none``, unless
given. ``summary.json`` is rebuilt after every run from every per-scene file of the split in the folder that
has the run's key: a run on a few scenes (``scene_ids``) adds to the summary instead of shrinking it; files
of another key (an earlier configuration) are listed as ``stale`` and scenes never run as ``not_run``.

Every result records the sha256 of the scene file it was made from (``scene_sha256``: the manifest's
checksum, which ``panoscan generate`` writes, else the file's own hash) and the summary the dataset's
identity (name, folder, config hash): a stored result counts for a scene only while the scene file is the
same, so a regenerated or different dataset under the same name is run and scored afresh and a summary
never mixes two datasets (results of another scene file are listed as ``replaced`` when run again, and as
``stale`` in a summary until then). A rerun skips the scenes whose result file is ``ok`` with the same
scene file, the same run key (a hash of the method name, version, configuration, alignment and metric set)
and no metric error. A scene that is ``ok`` with the same scene file and method key (name, version,
configuration) but another run key or a metric error is scored again from its stored ``.npz`` without
running the method (``rescore=True`` does this for every scene). Failed scenes are run again;
``force=True`` runs every scene again. Results of schema 2 (which record no scene checksum) are run again.

A metric that returns NaN with a :class:`benchmark.metrics.full_reference.MetricWarning` (BRISQUE without a
large enough valid rectangle, SSIM without a window inside the mask) is *undefined* on that scene: a result,
stored as null with its reason under ``metric_undefined``, counted apart (``n_undefined``), never averaged
in and never scored again on a rerun. Any other exception or non-finite value is a metric error
(``metric_errors``), and the scene is scored again on the next run.

A dataset whose split lists scenes that are not complete (an interrupted ``generate``: no scene file, or
not ``complete`` in ``manifest.json``) is refused, naming how many are missing; ``complete_only=True``
(``bench --complete-only``) runs the complete ones and lists the others as ``dataset_missing`` in the
summary, never as failures of the method.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmark._worker import peak_rss_mb
from benchmark.api import Reconstruction, check_requires
from panoscan import registry
from panoscan.config import apply_overrides, to_dict
from panoscan.dataset import SPLITS, Dataset, open_dataset, read_json, scene_checksums
from panoscan.errors import PanoScanError, UnknownNameError, did_you_mean, unknown_name
from panoscan.provenance import provenance

__all__ = ["run_benchmark", "RunResult", "Dataset", "open_dataset", "scene_checksums", "run_key", "method_key",
           "metric_specs",
           "RESULT_SCHEMA_VERSION", "SUMMARY_SCHEMA_VERSION", "ALIGNMENTS", "DEFAULT_PANO_SHAPE",
           "score_reconstruction"]

#: 2: the split is in the path, method_key and reconstruction.npz recorded, the summary covers the split.
#: 3: scene_sha256 and dataset_identity recorded (results of another scene file are not reused),
#: metric_undefined (NaN with its reason) apart from metric_errors; the summary lists dataset_missing.
RESULT_SCHEMA_VERSION = 3
SUMMARY_SCHEMA_VERSION = 3
ALIGNMENTS: tuple[str, ...] = ("none", "affine", "histogram")
#: Panorama shape for scenes without a ground-truth panorama and without a ``pano_shape`` attribute.
DEFAULT_PANO_SHAPE = (512, 1024)
#: Seconds a child may take to start (interpreter and imports) before it counts as failed to start.
START_LIMIT_S = 300.0
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+@-]*$")


# ----------------------------------------------------------------------------------------------------------
def _jsonable_range(rng: Sequence[float]) -> list[float | None]:
    return [None if (v is None or not math.isfinite(float(v))) else float(v) for v in rng]


def metric_specs(names: Sequence[str] | None = None) -> tuple[dict[str, Any], dict[str, dict[str, Any]], dict]:
    """Resolve the metric set from the registry.

    Args:
        names: metric names; None = every registered metric (those that cannot be imported, or whose
            extras are missing, are left out and reported).

    Returns:
        (metrics name -> Metric, specs name -> {kind, higher_is_better, range, unit, requires, version},
        unavailable name -> reason).

    Raises:
        UnknownNameError: a named metric is not registered.
        PanoScanError: a named metric cannot be loaded.
    """
    known = registry.names("metrics")
    explicit = names is not None
    wanted = list(dict.fromkeys(names)) if explicit else known
    metrics: dict[str, Any] = {}
    specs: dict[str, dict[str, Any]] = {}
    unavailable: dict[str, str] = {}
    for name in wanted:
        if name not in known:
            raise unknown_name("metric", name, known)
        try:
            m = registry.get("metrics", name)
            for attr in ("kind", "higher_is_better", "range", "fn"):
                if not hasattr(m, attr):
                    raise PanoScanError(f"metric {name!r} is not a benchmark.metrics.base.Metric (no {attr})")
            check_requires(tuple(getattr(m, "requires", ()) or ()), f"metric {name!r}")
        except PanoScanError as exc:
            if explicit:
                raise
            unavailable[name] = str(exc)
            continue
        metrics[name] = m
        specs[name] = {"kind": str(m.kind), "higher_is_better": bool(m.higher_is_better),
                       "range": _jsonable_range(m.range), "unit": str(getattr(m, "unit", "") or ""),
                       "requires": list(getattr(m, "requires", ()) or ()),
                       "version": str(getattr(m, "version", "1") or "1")}
    return metrics, specs, unavailable


def _key(fields: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def _method_fields(method: dict[str, Any]) -> dict[str, Any]:
    return {"method": method["name"], "version": method["version"], "config": method["config"]}


def run_key(method: dict[str, Any], alignment: str, specs: Mapping[str, Mapping[str, Any]]) -> str:
    """The rerun key: a hash of method name, version, configuration, alignment and metric set.

    ``specs`` are the metrics' (:func:`metric_specs`); a metric whose ``version`` is not "1" enters as
    ``name@version``, so a changed metric makes stored results score again.
    """
    names = [n if str(spec.get("version", "1")) == "1" else f"{n}@{spec['version']}" for n, spec in specs.items()]
    return _key({**_method_fields(method), "alignment": alignment, "metrics": sorted(names)})


def method_key(method: dict[str, Any]) -> str:
    """The key of a method's output: a hash of its name, version and configuration (not of the scoring)."""
    return _key(_method_fields(method))


# ----------------------------------------------------------------------------------------------------------
def _is_real(attrs: dict[str, Any]) -> bool:
    if bool(attrs.get("real", False)):
        return True
    src = attrs.get("source")
    return isinstance(src, dict) and str(src.get("kind", "")).lower() == "real"


def _maybe(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except (PanoScanError, KeyError, OSError, ValueError, AttributeError, TypeError):
        return None


@dataclass
class _SceneInfo:
    scene_id: str
    path: Path
    pano_shape: tuple[int, int]
    real: bool
    has_gt: bool
    has_gt_poses: bool
    num_events: int | None
    duration_s: float | None
    sha256: str = ""
    poses: str = "none"  # the stored trajectory: "ground_truth", "estimate" (a capture's IMU), or "none"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["path"] = str(self.path)
        d["pano_shape"] = list(self.pano_shape)
        return d


def _poses(attrs: dict[str, Any], has_trajectory: bool) -> str:
    """What a scene's stored trajectory is: ``ground_truth``, ``estimate`` or ``none``.

    A generated scene's trajectory is the scan itself; a capture's is ground truth only when its
    ``trajectory_source`` says so (``panoscan capture --trajectory-is-gt``), else an IMU-derived estimate,
    which trajectory metrics must not score against.
    """
    if not has_trajectory:
        return "none"
    src = attrs.get("trajectory_source")
    if isinstance(src, dict) and not bool(src.get("ground_truth", False)):
        return "estimate"
    if str(attrs.get("content", "scene")) == "capture" and not isinstance(src, dict):
        return "estimate"
    return "ground_truth"


def _scene_info(scene_id: str, path: Path, sha256: str = "") -> _SceneInfo:
    from panoscan.format import Scene as SceneFile

    with SceneFile(path) as f:
        attrs = dict(f.attrs)
        gt_shape = getattr(f, "pano_shape", None)  # the ground truth's shape without reading it
        if gt_shape is None and getattr(f, "has_gt", True):
            gt = _maybe(lambda: f.gt_luma)
            gt_shape = None if gt is None else np.shape(gt)[:2]
        if gt_shape is not None:
            shape = tuple(int(s) for s in gt_shape)
        elif attrs.get("pano_shape") is not None:
            shape = tuple(int(s) for s in attrs["pano_shape"])[:2]
        else:
            shape = DEFAULT_PANO_SHAPE
        traj = _maybe(lambda: f.trajectory)
        t_range = _maybe(lambda: f.t_range_us)
        poses = _poses(attrs, traj is not None and len(traj[0]) > 0)
        return _SceneInfo(scene_id=scene_id, path=path, pano_shape=shape, real=_is_real(attrs),
                          has_gt=gt_shape is not None, has_gt_poses=poses == "ground_truth", poses=poses,
                          num_events=_maybe(lambda: int(f.num_events)),
                          duration_s=None if t_range is None else (int(t_range[1]) - int(t_range[0])) * 1e-6,
                          sha256=sha256)


class _ContextCache:
    """The reference-free metrics' per-scene event context, built once per scene."""

    def __init__(self, cache_dir: Path | None = None) -> None:
        self._key: tuple | None = None
        self._value: Any = None
        self._error: Exception | None = None
        self.cache_dir = cache_dir

    def get(self, path: Path, shape: tuple[int, int]) -> Any:
        key = (str(path), shape)
        if key != self._key:
            self._key, self._value, self._error = key, None, None
            try:
                from benchmark.metrics.reference_free import EventContext

                kw = {} if self.cache_dir is None else {
                    "cache": self.cache_dir / f"{path.stem}-{shape[0]}x{shape[1]}.npz"}
                self._value = EventContext.from_scene(path, shape[0], shape[1], **kw)
            except Exception as exc:  # recorded per metric by the caller
                self._error = exc
        if self._error is not None:
            raise self._error
        return self._value


def _call(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, list[Any]]:
    """Call a metric, returning its value and the warnings it raised (``warnings.WarningMessage``)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = fn(*args, **kwargs)
    return value, list(caught)


def score_reconstruction(recon: Reconstruction, scene_file: Any, info: _SceneInfo, metrics: dict[str, Any],
                         alignment: str, explicit: bool, contexts: _ContextCache | None = None,
                         info_out: dict[str, Any] | None = None
                         ) -> tuple[dict[str, float | None], dict[str, str]]:
    """Score one validated reconstruction with every applicable metric.

    Args:
        recon: the validated reconstruction.
        scene_file: the open :class:`panoscan.format.Scene`.
        info: what the harness knows of the scene (shape, real, ground truth present).
        metrics: name -> Metric.
        alignment: the alignment mode before full-reference metrics.
        explicit: the metrics were named by the user (reference-free ones then run on every scene).
        contexts: the per-scene cache of reference-free contexts.
        info_out: receives ``alignment`` (the fitted alignment's record) and ``undefined`` (name -> reason
            of the metrics that returned NaN with a ``MetricWarning``) when given.

    Returns:
        (name -> value or None when it failed or is undefined, name -> "Type: message" of the failures).
        A metric that returns NaN with a ``MetricWarning`` is undefined on the scene: None in the values,
        its reason in ``info_out["undefined"]``, not a failure. Metrics that do not apply to the scene (no
        ground truth, no trajectory, synthetic scene for a reference-free metric) are absent from all.
    """
    from benchmark.metrics.full_reference import MetricWarning

    info_out = info_out if info_out is not None else {}
    contexts = contexts or _ContextCache()
    values: dict[str, float | None] = {}
    errors: dict[str, str] = {}
    undefined: dict[str, str] = {}
    info_out["undefined"] = undefined
    gt: tuple[np.ndarray, np.ndarray] | None = None
    aligned: np.ndarray | None = None
    ref_traj: Any = None

    for name, metric in metrics.items():
        kind = str(metric.kind)
        try:
            if kind == "full_reference":
                if not info.has_gt:
                    continue
                if gt is None:
                    gt = (np.asarray(scene_file.gt_luma, dtype=np.float32),
                          np.asarray(scene_file.gt_mask).astype(bool))
                mask = gt[1] & recon.mask
                if not mask.any():
                    raise PanoScanError("the ground-truth mask and the method's mask do not overlap")
                if aligned is None:
                    aligned = recon.luma
                    if alignment != "none":
                        from benchmark.metrics.full_reference import align

                        out = align(recon.luma, gt[0], mask, alignment)
                        out, align_info = out if isinstance(out, tuple) else (out, {"mode": alignment})
                        aligned = np.clip(np.asarray(out, dtype=np.float32), 0.0, 1.0)
                        info_out["alignment"] = align_info
                value = _call(metric.fn, aligned, gt[0], mask=mask)
            elif kind == "reference_free":
                if not (info.real or explicit) or info.poses == "none":
                    continue  # synthetic scenes unless asked; never without poses to map the events
                ctx = contexts.get(info.path, info.pano_shape)
                value = _call(metric.fn, recon.luma, ctx, mask=recon.mask)
            elif kind == "trajectory":
                if recon.trajectory is None or not info.has_gt_poses:
                    continue
                if ref_traj is None:
                    ref_traj = scene_file.trajectory
                value = _call(metric.fn, recon.trajectory[0], recon.trajectory[1], ref_traj[0], ref_traj[1])
            else:
                raise PanoScanError(f"metric {name!r} has unknown kind {kind!r} (known: full_reference, "
                                    "reference_free, trajectory)")
            value, caught = value
            value = float(value)
            reasons = [str(w.message) for w in caught if issubclass(w.category, MetricWarning)]
            if math.isnan(value) and reasons:  # undefined on this input, with its reason: a result
                values[name] = None
                undefined[name] = "; ".join(reasons)
                continue
            if not math.isfinite(value):
                why = f" ({'; '.join(str(w.message) for w in caught)})" if caught else ""
                raise PanoScanError(f"metric {name!r} returned a non-finite value ({value}){why}")
            values[name] = value
        except Exception as exc:  # a failing metric is recorded, never silently dropped
            values[name] = None
            errors[name] = f"{type(exc).__name__}: {exc}"
    return values, errors


# ----------------------------------------------------------------------------------------------------------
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


@dataclass
class _Job:
    info: _SceneInfo
    work: Path
    proc: subprocess.Popen | None = None
    log: Any = None
    launched: float = 0.0
    started: float | None = None  # time.time() when the child began building the method
    status: str | None = None
    rusage: Any = None
    returncode: int | None = None
    peak_mb: float | None = None  # the child's VmHWM, sampled while it runs

    @property
    def files(self) -> dict[str, Path]:
        sid = self.info.scene_id
        return {k: self.work / f"{sid}.{k}" for k in ("job.json", "result.json", "recon.npz", "started", "log")}


def _child_env(threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    paths = [p for p in sys.path if p and Path(p).is_dir()]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    if threads is not None:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
            env[var] = str(int(threads))
    return env


def _launch(job: _Job, method: dict[str, Any], ref: str, env: dict[str, str]) -> None:
    f = job.files
    spec = {"method": method["name"], "method_ref": ref, "config": method["config"],
            "scene_path": str(job.info.path.resolve()), "scene_id": job.info.scene_id,
            "pano_shape": list(job.info.pano_shape), "out_npz": str(f["recon.npz"]),
            "out_json": str(f["result.json"]), "started": str(f["started"])}
    f["job.json"].write_text(json.dumps(spec))
    job.log = open(f["log"], "wb")  # closed in _reap
    job.launched = time.time()
    job.proc = subprocess.Popen([sys.executable, "-m", "benchmark._worker", str(f["job.json"])],
                                stdin=subprocess.DEVNULL, stdout=job.log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True)


def _kill(job: _Job) -> None:
    if job.proc is None:
        return
    try:
        os.killpg(job.proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        _, status, ru = os.wait4(job.proc.pid, 0)
        job.rusage, job.returncode = ru, os.waitstatus_to_exitcode(status)
    except ChildProcessError:
        pass
    job.proc.returncode = job.returncode if job.returncode is not None else -9


def _poll(job: _Job, timeout_s: float | None) -> bool:
    """True when the job's child has ended (exited, or killed here for its time-out)."""
    if job.proc is None:
        return True
    pid, status, ru = os.wait4(job.proc.pid, os.WNOHANG)
    if pid:
        job.rusage, job.returncode = ru, os.waitstatus_to_exitcode(status)
        job.proc.returncode = job.returncode
        return True
    hwm = peak_rss_mb(job.proc.pid)
    if hwm is not None:
        job.peak_mb = max(job.peak_mb or 0.0, hwm)
    now = time.time()
    if job.started is None and job.files["started"].exists():
        try:
            job.started = float(job.files["started"].read_text() or now)
        except ValueError:
            job.started = now
    if job.started is not None and timeout_s is not None and now - job.started > timeout_s:
        _kill(job)
        job.status = "timeout"
        return True
    if job.started is None and now - job.launched > START_LIMIT_S + (timeout_s or 0):
        _kill(job)
        job.status = "no-start"
        return True
    return False


def _tail(path: Path, lines: int = 20) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.rstrip().splitlines()[-lines:])


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=2, default=str, allow_nan=False))
    os.replace(tmp, path)


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max()),
            "n": int(a.size)}


def _build_method(method_name: str, method_args: Any) -> tuple[type, Any, dict[str, Any], str]:
    cls = registry.get("methods", method_name)
    from benchmark.api import Method

    if not (isinstance(cls, type) and issubclass(cls, Method)):
        raise PanoScanError(f"method {method_name!r} ({registry.target('methods', method_name)}) is not a "
                            "benchmark.Method subclass")
    cfg_cls = cls.Config
    if method_args is None:
        cfg = cfg_cls()
    elif isinstance(method_args, cfg_cls):
        cfg = method_args
    elif isinstance(method_args, dict):
        cfg = apply_overrides(cfg_cls(), dict(method_args))
    elif isinstance(method_args, (list, tuple)):
        cfg = apply_overrides(cfg_cls(), list(method_args))
    else:
        raise PanoScanError(f"method_args must be a dict, key=value strings or a {cfg_cls.__name__}, "
                            f"got {type(method_args).__name__}")
    instance = cls(cfg)  # validates the configuration here, before any scene runs
    desc = instance.describe()
    desc["name"] = method_name
    desc["config"] = to_dict(cfg)
    return cls, cfg, desc, registry.target("methods", method_name)


def _save_scene_images(scene_dir: Path, scene_file: Any, info: _SceneInfo) -> str | None:
    """GT and event image of a scene for the leaderboard's grid; returns a note on failure.

    Written once per scene file: ``scene.json`` beside them records the scene file's sha256, and images
    made from another scene file (a regenerated or different dataset of the same name) are made again.
    """
    from benchmark.images import accumulate_events, normalise_event_map, write_png

    notes = []
    marker = scene_dir / "scene.json"
    if (read_json(marker) or {}).get("scene_sha256") != info.sha256:
        for name in ("gt.png", "events.png"):
            (scene_dir / name).unlink(missing_ok=True)
        _write_json(marker, {"scene_id": info.scene_id, "scene_sha256": info.sha256, "path": str(info.path.resolve())})
    if info.has_gt and not (scene_dir / "gt.png").exists():
        try:
            write_png(scene_dir / "gt.png", np.asarray(scene_file.gt_luma, dtype=np.float32))
        except Exception as exc:  # images are a convenience: never fail a scene for them
            notes.append(f"gt.png: {type(exc).__name__}: {exc}")
    if info.poses != "none" and not (scene_dir / "events.png").exists():
        try:
            emap = accumulate_events(scene_file, info.pano_shape)
            write_png(scene_dir / "events.png", normalise_event_map(emap, 99.0))
        except Exception as exc:
            notes.append(f"events.png: {type(exc).__name__}: {exc}")
    return "; ".join(notes) or None


def _default_label(method_name: str, alignment: str) -> str:
    return method_name if alignment == "none" else f"{method_name}@{alignment}"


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


def _check_threads(threads: Any) -> int | None:
    """``threads`` as an int >= 1, or None.

    Raises:
        PanoScanError: not a whole number >= 1.
    """
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or int(threads) < 1:
        raise PanoScanError(f"threads must be a whole number >= 1 (or unset, for the libraries' defaults), "
                            f"got {threads!r}")
    return int(threads)


def _refuse_incomplete(ds: Dataset, split: str, ids: list[str], missing: list[str]) -> PanoScanError:
    """The error for chosen scenes that the dataset lacks (an interrupted or failed generate)."""
    shown = ", ".join(missing[:5]) + (f", ... ({len(missing)} in all)" if len(missing) > 5 else "")
    cmd = ds.last_command()
    again = f"rerun `{cmd}`" if cmd else "rerun the `panoscan generate` command that made it"
    n_ok = len(ids) - len(missing)
    only = (f", or pass --complete-only (complete_only=True) to bench only the {n_ok} complete "
            f"scene{'s' if n_ok != 1 else ''}" if n_ok else "")
    return PanoScanError(f"{ds.root} is incomplete: {len(missing)} of the {len(ids)} chosen scenes of split "
                         f"{split!r} are not complete (no scene file, or not 'complete' in manifest.json: "
                         f"{shown}); {again} to finish the dataset (it resumes){only}")


def run_benchmark(method_name: str, data_dir: str | Path, split: str = "test", scene_ids: Sequence[str] | None = None,
                  method_args: Any = None, workers: int = 1, timeout_s: float | None = None,
                  out_dir: str | Path | None = None, metrics: Sequence[str] | None = None,
                  alignment: str = "none", *, label: str | None = None, threads: int | None = None,
                  scene_images: bool = True, progress: bool | Callable[[dict[str, Any]], None] = False,
                  rescore: bool = False, force: bool = False, complete_only: bool = False) -> RunResult:
    """Run a registered method over a split, score it and write the result files.

    Which scenes run: a scene whose result is ``ok`` for the same scene file (``scene_sha256``) with the
    same run key and no metric error is skipped; one that is ``ok`` for the same scene file with the same
    method key (name, version, configuration) and a stored full-precision reconstruction is scored again
    without running the method (its metric set or alignment changed, a metric failed, or ``rescore``);
    every other scene (failed, never run, another configuration, another scene file) runs.

    Args:
        method_name: a name in the ``methods`` registry.
        data_dir: the dataset folder.
        split: which ``splits/<split>.txt``.
        scene_ids: a subset of the split (in this order); None = the whole split. The summary still covers
            every scene of the split with a result of this run key on the same scene file.
        method_args: configuration overrides: a dict, ``key=value`` strings, or a Config instance.
        workers: how many scenes run at a time (one child process each), >= 1.
        timeout_s: wall-clock limit per scene for the method (its setup and reconstruction, not the
            interpreter start), > 0; None = no limit.
        out_dir: the results root (default ``results``).
        metrics: metric names; None = every registered metric that can be loaded.
        alignment: ``none`` (the paper's protocol), ``affine`` or ``histogram`` before full-reference metrics.
        label: the results folder and leaderboard row name (default the method name, with ``@<alignment>``
            appended when the alignment is not ``none``), to keep runs with different configurations apart.
        threads: when set (>= 1), OMP/MKL/OpenBLAS/Numba thread counts of each child.
        scene_images: store the ground truth and event image of each scene for the leaderboard's grid.
        progress: True for a tqdm bar on stderr, or a callable called with each scene's record.
        rescore: score again every chosen scene with a stored reconstruction of this method key (no method
            run); scenes without one run as usual.
        force: run the method on every chosen scene again, whatever is stored.
        complete_only: when some chosen scenes are not complete in the dataset (an interrupted
            ``generate``), run the complete ones and list the others as ``dataset_missing`` in the summary
            instead of refusing.

    Returns:
        The :class:`RunResult` (summary as written to ``summary.json``).

    Raises:
        PanoScanError: bad arguments, a dataset that is not one, an unknown method, metric, split or
            scene, an empty split, a missing extra, chosen scenes missing from the dataset (unless
            ``complete_only``). Failures of the method on a scene are recorded, not raised.
    """
    t_run = time.perf_counter()
    if alignment not in ALIGNMENTS:
        raise unknown_name("alignment", alignment, ALIGNMENTS)
    if int(workers) < 1:
        raise PanoScanError(f"workers must be >= 1, got {workers}")
    workers = int(workers)
    threads = _check_threads(threads)
    if timeout_s is not None and not float(timeout_s) > 0:
        raise PanoScanError(f"timeout must be > 0 seconds, got {timeout_s}")
    label = label or _default_label(method_name, alignment)
    if not _SAFE.match(label) or label.startswith("_"):
        raise PanoScanError(f"label {label!r} must be a plain file name (letters, digits, . _ + @ -)")
    if not _SAFE.match(str(split)):
        raise PanoScanError(f"split {split!r} must be a plain name (letters, digits, . _ + @ -), e.g. test")

    ds = open_dataset(data_dir)
    split_ids = ds.split(split)
    if not split_ids:
        raise PanoScanError(f"split {split!r} of {ds.root} is empty ({ds.root / 'splits' / f'{split}.txt'} "
                            "lists no scenes)")
    ids = split_ids if scene_ids is None else _select_scenes(ds, split, split_ids, scene_ids)
    dataset_missing = ds.incomplete(split_ids)
    missing = [sid for sid in ids if sid in dataset_missing]
    if missing and (not complete_only or len(missing) == len(ids)):
        raise _refuse_incomplete(ds, split, ids, missing)
    ids = [sid for sid in ids if sid not in dataset_missing]
    cls, _cfg, method, ref = _build_method(method_name, method_args)
    check_requires(tuple(cls.requires or ()), f"method {method_name!r}")
    metric_objs, specs, unavailable = metric_specs(metrics)
    if alignment != "none":
        try:
            from benchmark.metrics.full_reference import align  # noqa: F401
        except ImportError as exc:
            raise PanoScanError(f"alignment {alignment!r} needs benchmark.metrics.full_reference.align: {exc}") \
                from None
    key = run_key(method, alignment, specs)
    mkey = method_key(method)

    out_root = Path(out_dir) if out_dir is not None else Path("results")
    present = [sid for sid in split_ids if sid not in dataset_missing]
    checksums = scene_checksums(ds, present, out_root / ".cache" / ds.name / "checksums.json")
    mdir = out_root / ds.name / split / label
    (mdir / "reconstructions").mkdir(parents=True, exist_ok=True)
    prov = provenance()

    records: dict[str, dict[str, Any]] = {}
    todo: list[str] = []
    to_rescore: list[tuple[str, dict[str, Any]]] = []
    replaced: list[str] = []
    for sid in ids:
        rec = read_json(mdir / f"{sid}.json")
        if rec and rec.get("scene_sha256") != checksums[sid]:
            replaced.append(sid)  # a result of another scene file (or of schema 2, which records none)
            todo.append(sid)
            continue
        ok = bool(rec) and rec.get("status") == "ok"
        if force or not ok:
            todo.append(sid)
        elif rec.get("run_key") == key and not rec.get("metric_errors") and not rescore:
            rec["skipped"] = True
            records[sid] = rec
        elif rec.get("method_key") == mkey and _stored_npz(mdir, rec) is not None:
            to_rescore.append((sid, rec))
        else:
            todo.append(sid)

    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=len(ids), initial=len(records), desc=f"bench {label}", unit="scene",
                   file=sys.stderr, dynamic_ncols=True)
    notify = progress if callable(progress) else None

    base = {"schema_version": RESULT_SCHEMA_VERSION, "kind": "panoscan.result", "dataset": ds.name,
            "data_dir": str(ds.root.resolve()), "dataset_identity": ds.identity(), "split": split,
            "method": method, "label": label, "run_key": key, "method_key": mkey, "alignment": alignment,
            "metric_specs": specs}
    env = _child_env(threads)
    contexts = _ContextCache(out_root / ".cache" / ds.name)
    scoring = _Scoring(metrics=metric_objs, alignment=alignment, explicit=metrics is not None, contexts=contexts,
                       mdir=mdir, scenes_dir=out_root / ds.name / "_scenes", scene_images=scene_images)

    def finish(sid: str, rec: dict[str, Any]) -> None:
        rec = {**base, "scene_id": sid, "scene_sha256": checksums[sid], **rec,
               "provenance": {**prov, "created": _now()}}
        _write_json(mdir / f"{sid}.json", rec)
        records[sid] = rec
        if bar is not None:
            bar.update(1)
            if rec["status"] != "ok":
                bar.write(f"{sid}: {rec['status']}: {rec['error']['type']}: {rec['error']['message']}")
        if notify is not None:
            notify(rec)

    with tempfile.TemporaryDirectory(prefix="panoscan-bench-") as tmp:
        work = Path(tmp)
        pending: list[_Job] = []

        def queue(sid: str) -> None:
            """Queue the method's run on a scene, or record why the scene cannot be run."""
            path = ds.scene_path(sid)
            if not path.is_file():
                finish(sid, _failure("error", "MissingSceneFile", f"scene file {path} does not exist"))
                return
            try:
                info = _scene_info(sid, path, checksums[sid])
            except Exception as exc:
                finish(sid, _failure("error", type(exc).__name__, f"{path}: cannot read the scene: {exc}"))
                return
            pending.append(_Job(info=info, work=work))

        for sid in todo:
            queue(sid)
        running: list[_Job] = []
        try:
            while pending or running or to_rescore:
                while pending and len(running) < workers:
                    job = pending.pop(0)
                    _launch(job, method, ref, env)
                    running.append(job)
                done = [j for j in running if _poll(j, timeout_s)]
                if not done:
                    if to_rescore:  # score stored reconstructions while the methods run
                        sid, old = to_rescore.pop(0)
                        new = _rescore(sid, old, ds.scene_path(sid), scoring, checksums[sid])
                        if new is None:  # the stored reconstruction is unusable: run the method
                            queue(sid)
                        else:
                            finish(sid, new)
                    else:
                        time.sleep(0.02)
                    continue
                for job in done:
                    running.remove(job)
                    finish(job.info.scene_id, _reap(job, timeout_s, scoring))
        finally:
            for job in running:
                _kill(job)
                if job.log:
                    job.log.close()
            if bar is not None:
                bar.close()

    # the summary covers every scene of the split with a result of this run key on the same scene file,
    # not only this call's
    stale, not_run = [], []
    for sid in split_ids:
        if sid in records or sid in dataset_missing:
            continue
        rec = read_json(mdir / f"{sid}.json")
        if rec is None:
            not_run.append(sid)
        elif rec.get("run_key") != key or rec.get("scene_sha256") != checksums[sid]:
            stale.append(sid)
        else:
            rec["skipped"] = True
            records[sid] = rec
    included = [sid for sid in split_ids if sid in records]
    summary = _summary(base, included, records, specs, unavailable, prov, workers, timeout_s, threads,
                       time.perf_counter() - t_run, ref, metric_objs)
    summary["split_scenes"] = len(split_ids)
    summary["not_run"] = not_run
    summary["stale"] = stale
    summary["dataset_missing"] = dataset_missing
    summary["replaced"] = replaced
    summary["requested"] = ids
    _write_json(mdir / "summary.json", summary)
    return RunResult(summary=summary, summary_path=mdir / "summary.json", method_dir=mdir,
                     records={sid: records[sid] for sid in included})


def _now() -> str:
    from panoscan.provenance import utc_now

    return utc_now()


def _failure(status: str, kind: str, message: str, traceback: str = "", **extra: Any) -> dict[str, Any]:
    return {"status": status, "error": {"type": kind, "message": message, "traceback": traceback},
            "metrics": {}, "metric_errors": {}, **extra}


@dataclass
class _Scoring:
    """Everything scoring needs, the same for every scene of a run."""

    metrics: dict[str, Any]
    alignment: str
    explicit: bool
    contexts: _ContextCache
    mdir: Path
    scenes_dir: Path
    scene_images: bool


def _stored_npz(mdir: Path, rec: dict[str, Any]) -> Path | None:
    rel = (rec.get("reconstruction") or {}).get("npz")
    if not rel:
        return None
    path = mdir / rel
    return path if path.is_file() else None


def _load_recon(path: Path) -> Reconstruction:
    with np.load(path) as z:
        traj = (z["traj_t_us"], z["traj_q"]) if "traj_t_us" in z else None
        return Reconstruction(luma=z["luma"], mask=z["mask"], trajectory=traj)


def _score(recon: Reconstruction, info: _SceneInfo, sc: _Scoring, npz_src: Path | None) -> dict[str, Any]:
    """Score a reconstruction, store its images (and its full-precision ``.npz``); the record's scoring part."""
    from benchmark.images import write_png
    from panoscan.format import Scene as SceneFile

    t0 = time.perf_counter()
    note = None
    with SceneFile(info.path) as sf:
        extra_info: dict[str, Any] = {}
        values, errors = score_reconstruction(recon, sf, info, sc.metrics, sc.alignment, sc.explicit, sc.contexts,
                                              extra_info)
        if sc.scene_images:
            note = _save_scene_images(sc.scenes_dir / info.scene_id, sf, info)
    scoring_s = time.perf_counter() - t0

    sid = info.scene_id
    images = {"luma": f"reconstructions/{sid}.png", "npz": f"reconstructions/{sid}.npz"}
    write_png(sc.mdir / images["luma"], recon.luma)
    if npz_src is not None:
        shutil.move(str(npz_src), str(sc.mdir / images["npz"]))
    mask_path = sc.mdir / "reconstructions" / f"{sid}.mask.png"
    if not recon.mask.all():
        write_png(mask_path, recon.mask.astype(np.uint8) * 255)
        images["mask"] = f"reconstructions/{sid}.mask.png"
    elif mask_path.exists():
        mask_path.unlink()
    out = {"metrics": values, "metric_errors": errors, "metric_undefined": extra_info.get("undefined", {}),
           "scoring_s": scoring_s,
           "reconstruction": {**images, "mask_fraction": float(recon.mask.mean()),
                              "has_trajectory": recon.trajectory is not None},
           "alignment_fit": extra_info.get("alignment", {"mode": sc.alignment})}
    if note:
        out["notes"] = note
    return out


def _rescore(sid: str, old: dict[str, Any], path: Path, sc: _Scoring, sha256: str = "") -> dict[str, Any] | None:
    """Score a stored reconstruction again; None when it (or the scene) cannot be read."""
    npz = _stored_npz(sc.mdir, old)
    if npz is None or not path.is_file():
        return None
    try:
        info = _scene_info(sid, path, sha256)
        recon = _load_recon(npz).validated(info.pano_shape)
    except Exception:  # a damaged or foreign file: the method runs again
        return None
    scored = _score(recon, info, sc, None)
    keep = {k: v for k, v in old.items() if k in ("peak_memory_mb", "memory", "returncode", "extra", "scene")}
    timings = {**(old.get("timings") or {}), "scoring_s": scored.pop("scoring_s")}
    return {"status": "ok", "error": None, **keep, **scored, "timings": timings, "rescored": True,
            "reconstructed": (old.get("provenance") or {}).get("created")}


def _reap(job: _Job, timeout_s: float | None, sc: _Scoring) -> dict[str, Any]:
    """Turn an ended child into the scene's result record (scoring it when it succeeded)."""
    if job.log:
        job.log.close()
    f = job.files
    peak_mb = job.peak_mb  # the child's own report (below) is preferred when it finished
    if peak_mb is None and job.rusage is not None:
        peak_mb = job.rusage.ru_maxrss / 1024.0  # no /proc: includes the parent's size before exec
    wall = time.time() - job.launched
    common = {"scene": job.info.to_dict(), "peak_memory_mb": peak_mb,
              "timings": {"wall_s": wall}, "returncode": job.returncode}
    if job.status == "timeout":
        return _failure("timeout", "Timeout", f"the method ran past the time-out of {timeout_s:g} s and was "
                        "killed", _tail(f["log"]), **common)
    if job.status == "no-start":
        return _failure("error", "WorkerStartError", f"the worker did not start within {START_LIMIT_S:g} s",
                        _tail(f["log"]), **common)
    res = read_json(f["result.json"])
    if res is None:
        code = job.returncode
        why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return _failure("error", "WorkerCrashed", f"the worker process ended without a result ({why}; "
                        "out of memory or a crash in native code?)", _tail(f["log"]), **common)
    if res.get("rss_end_mb") is not None:
        common["peak_memory_mb"] = max(float(res["rss_end_mb"]), peak_mb or 0.0)
    common["timings"].update({k: res[k] for k in ("setup_s", "end_to_end_s", "event_io_s") if k in res})
    common["timings"]["stages"] = res.get("stages", {})
    common["memory"] = {k: res[k] for k in ("rss_start_mb", "rss_method_mb", "rss_end_mb") if k in res}
    if res.get("status") != "ok":
        err = res.get("error") or {"type": "UnknownError", "message": "no error recorded", "traceback": ""}
        return _failure("error", err["type"], err["message"], err.get("traceback", ""), **common)

    recon = _load_recon(f["recon.npz"])
    scored = _score(recon, job.info, sc, f["recon.npz"])
    common["timings"]["scoring_s"] = scored.pop("scoring_s")
    return {"status": "ok", "error": None, **scored, **common, "extra": res.get("extra", {})}


def _summary(base: dict[str, Any], ids: list[str], records: dict[str, dict[str, Any]], specs: dict[str, Any],
             unavailable: dict[str, str], prov: dict[str, Any], workers: int, timeout_s: float | None,
             threads: int | None, wall: float, ref: str, metric_objs: dict[str, Any]) -> dict[str, Any]:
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
            rec = _failure("error", "NotRun", "the scene was not run")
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
                          "poses": (rec.get("scene") or {}).get("poses")}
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
    aggregate = {m: {**_stats(vals[m]), "n_failed": missing[m], "n_undefined": n_undefined[m]} for m in specs}
    timing = {k: _stats(v) for k, v in timing_vals.items()}
    timing["stages"] = {k: _stats(v) for k, v in sorted(stage_vals.items())}
    timing["peak_memory_mb"] = _stats(mem)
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
