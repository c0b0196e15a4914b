"""Scoring one reconstruction: the metric set, the scene's facts, the metrics by kind, the stored images.

The harness calls :func:`score` (a method's fresh output) and :func:`rescore` (a stored ``.npz``) once per
scene, in the parent process; which metric applies to which scene is docs/BENCHMARK.md "Scoring".
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.api import Reconstruction, check_requires
from benchmark.results import write_json
from panoscan import registry
from panoscan.dataset import read_json
from panoscan.errors import PanoScanError, unknown_name
from panoscan.format import Scene as SceneFile
from panoscan.images import accumulate_events, normalise_event_map, write_png

__all__ = ["DEFAULT_PANO_SHAPE", "metric_specs", "SceneInfo", "scene_info", "ContextCache", "score_reconstruction",
           "Scoring", "score", "rescore", "stored_npz", "load_recon", "save_scene_images"]

#: Panorama shape for scenes without a ground-truth panorama and without a ``pano_shape`` attribute.
DEFAULT_PANO_SHAPE = (512, 1024)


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
class SceneInfo:
    """What the harness knows of a scene before running a method on it."""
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
        """JSON-able form (the ``scene`` entry of a result record)."""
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


def scene_info(scene_id: str, path: Path, sha256: str = "") -> SceneInfo:
    """Read a scene file's facts (shape, ground truth, poses, events) without reading its events."""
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
        return SceneInfo(scene_id=scene_id, path=path, pano_shape=shape, real=_is_real(attrs),
                          has_gt=gt_shape is not None, has_gt_poses=poses == "ground_truth", poses=poses,
                          num_events=_maybe(lambda: int(f.num_events)),
                          duration_s=None if t_range is None else (int(t_range[1]) - int(t_range[0])) * 1e-6,
                          sha256=sha256)


class ContextCache:
    """The reference-free metrics' per-scene event context, built once per scene."""

    def __init__(self, cache_dir: Path | None = None) -> None:
        self._key: tuple | None = None
        self._value: Any = None
        self._error: Exception | None = None
        self.cache_dir = cache_dir

    def get(self, path: Path, shape: tuple[int, int]) -> Any:
        """The context of a scene file at a panorama shape (the error of building it again raised)."""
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
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = fn(*args, **kwargs)
    return value, list(caught)


def _gauge_skipped_reason(gauge: str, recon: Reconstruction, uses_gt_poses: bool) -> str:
    """Why gauge alignment does not apply (recorded as the scene's ``gauge`` reason)."""
    return ("--gauge none" if gauge == "none" else "no trajectory returned" if recon.trajectory is None
            else "the method uses ground-truth poses" if uses_gt_poses else "the scene has no ground-truth poses")


class _SceneInputs:
    """What the metrics of one scene share, each computed once on first use.

    The gauge-framed luma and mask (or the fit's error, raised again for every metric that needs them), the
    ground truth, the alignment-corrected luma of the full-reference metrics, and the GT trajectory. Lazy so
    that a scene whose metrics need none of them (e.g. trajectory metrics only) never reads or fits them.
    """

    def __init__(self, recon: Reconstruction, scene_file: Any, alignment: str, applies: bool,
                 info_out: dict[str, Any]) -> None:
        self.recon, self.scene_file, self.alignment, self.applies = recon, scene_file, alignment, applies
        self.info_out = info_out
        self._framed: dict[str, Any] = {}
        self._gt: tuple[np.ndarray, np.ndarray] | None = None
        self._aligned: np.ndarray | None = None
        self._ref_traj: Any = None

    def in_gt_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The reconstruction's (luma, mask) in the ground-truth frame (as returned when the gauge is off)."""
        from benchmark.gauge import align_to_gt

        if not self.applies:
            return self.recon.luma, self.recon.mask
        framed = self._framed
        if not framed:
            try:
                luma, mask, fit = align_to_gt(self.recon.luma, self.recon.mask, self.recon.trajectory,
                                              self.scene_file.trajectory)
                framed["value"] = (luma, mask)
                self.info_out["gauge"] = fit.to_dict()
            except Exception as exc:  # every metric that needs the frame records it
                framed["error"] = PanoScanError(f"gauge alignment failed: {type(exc).__name__}: {exc}")
                self.info_out["gauge"] = {"mode": "trajectory", "error": str(framed["error"])}
        if "error" in framed:
            raise framed["error"]
        return framed["value"]

    def gt(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene's (GT luma float32, GT mask bool)."""
        if self._gt is None:
            self._gt = (np.asarray(self.scene_file.gt_luma, dtype=np.float32),
                        np.asarray(self.scene_file.gt_mask).astype(bool))
        return self._gt

    def aligned(self, luma: np.ndarray, gt_luma: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``luma`` after the ``alignment`` mode's fit to the GT (the first call's; its record in ``info_out``)."""
        if self._aligned is None:
            self._aligned = luma
            if self.alignment != "none":
                from benchmark.metrics.full_reference import align

                out = align(luma, gt_luma, mask, self.alignment)
                out, align_info = out if isinstance(out, tuple) else (out, {"mode": self.alignment})
                self._aligned = np.clip(np.asarray(out, dtype=np.float32), 0.0, 1.0)
                self.info_out["alignment"] = align_info
        return self._aligned

    def ref_traj(self) -> Any:
        """The scene's ground-truth (t, q)."""
        if self._ref_traj is None:
            self._ref_traj = self.scene_file.trajectory
        return self._ref_traj


def _run_metric(name: str, metric: Any, recon: Reconstruction, info: SceneInfo, inputs: _SceneInputs,
                contexts: ContextCache, explicit: bool) -> tuple[Any, list[Any]] | None:
    """(value, warnings) of one metric on the scene, or None when the metric does not apply to it."""
    kind = str(metric.kind)
    if kind == "full_reference":
        if not info.has_gt:
            return None
        gt_luma, gt_mask = inputs.gt()
        luma, rmask = inputs.in_gt_frame()
        mask = gt_mask & rmask
        if not mask.any():
            raise PanoScanError("the ground-truth mask and the method's mask do not overlap"
                                + (" after gauge alignment" if inputs.applies else ""))
        return _call(metric.fn, inputs.aligned(luma, gt_luma, mask), gt_luma, mask=mask)
    if kind == "reference_free":
        if not (info.real or explicit) or info.poses == "none":
            return None  # synthetic scenes unless asked; never without poses to map the events
        ctx = contexts.get(info.path, info.pano_shape)
        luma, rmask = inputs.in_gt_frame()  # the events are mapped with the scene's stored poses
        return _call(metric.fn, luma, ctx, mask=rmask)
    if kind == "trajectory":
        if recon.trajectory is None or not info.has_gt_poses:
            return None
        ref = inputs.ref_traj()
        return _call(metric.fn, recon.trajectory[0], recon.trajectory[1], ref[0], ref[1])
    raise PanoScanError(f"metric {name!r} has unknown kind {kind!r} (known: full_reference, "
                        "reference_free, trajectory)")


def _checked_value(name: str, value: Any, caught: list[Any]) -> float | str | None:
    """A metric's stored value: a float, ``"inf"`` / ``"-inf"``, or None when undefined (NaN + MetricWarning).

    Raises:
        PanoScanError: NaN without a ``MetricWarning`` saying why (a bug in the metric, recorded as a failure).
    """
    from benchmark.metrics.full_reference import MetricWarning

    value = float(value)
    if math.isnan(value) and any(issubclass(w.category, MetricWarning) for w in caught):
        return None  # undefined on this input, with its reason: a result
    if math.isnan(value):
        why = f" ({'; '.join(str(w.message) for w in caught)})" if caught else ""
        raise PanoScanError(f"metric {name!r} returned NaN without a MetricWarning saying why{why}")
    # +-inf is a value (PSNR of identical images is +inf by definition): JSON has no inf, so it is
    # stored as the string "inf" / "-inf", which float() reads back
    return value if math.isfinite(value) else ("inf" if value > 0 else "-inf")


def score_reconstruction(recon: Reconstruction, scene_file: Any, info: SceneInfo, metrics: dict[str, Any],
                         alignment: str, explicit: bool, contexts: ContextCache | None = None,
                         info_out: dict[str, Any] | None = None, *, gauge: str = "trajectory",
                         uses_gt_poses: bool = False
                         ) -> tuple[dict[str, float | None], dict[str, str]]:
    """Score one validated reconstruction with every applicable metric.

    Gauge alignment (:mod:`benchmark.gauge`) comes first: with ``gauge="trajectory"``, a reconstruction
    that carries its own trajectory, of a method that does not use GT poses, on a scene with GT poses, has
    its luma and mask re-sampled into the ground-truth frame (``R0`` fitted on the trajectories) before the
    full-reference and reference-free metrics; trajectory metrics see the trajectory as returned. Any
    other reconstruction is scored in the frame it returned, which must be the ground truth's.

    Args:
        recon: the validated reconstruction.
        scene_file: the open :class:`panoscan.format.Scene`.
        info: what the harness knows of the scene (shape, real, ground truth present).
        metrics: name -> Metric.
        alignment: the alignment mode before full-reference metrics.
        explicit: the metrics were named by the user (reference-free ones then run on every scene).
        contexts: the per-scene cache of reference-free contexts.
        info_out: receives ``alignment`` (the fitted alignment's record), ``gauge`` (the fitted gauge's
            record, :meth:`benchmark.gauge.GaugeFit.to_dict`, or ``{"mode": "none", "reason": ...}``) and
            ``undefined`` (name -> reason of the metrics that returned NaN with a ``MetricWarning``) when given.
        gauge: ``trajectory`` or ``none`` (:data:`benchmark.gauge.GAUGES`).
        uses_gt_poses: whether the method declares ``uses_gt_poses`` (then it works in the GT frame).

    Returns:
        (name -> value or None when it failed or is undefined, name -> "Type: message" of the failures).
        A metric that returns NaN with a ``MetricWarning`` is undefined on the scene: None in the values,
        its reason in ``info_out["undefined"]``, not a failure. Metrics that do not apply to the scene (no
        ground truth, no trajectory, synthetic scene for a reference-free metric) are absent from all.
    """
    from benchmark.gauge import gauge_applies
    from benchmark.metrics.full_reference import MetricWarning

    info_out = info_out if info_out is not None else {}
    applies = gauge_applies(gauge, has_trajectory=recon.trajectory is not None, uses_gt_poses=uses_gt_poses,
                            has_gt_poses=info.has_gt_poses)
    if not applies:
        info_out["gauge"] = {"mode": "none", "reason": _gauge_skipped_reason(gauge, recon, uses_gt_poses)}
    inputs = _SceneInputs(recon, scene_file, alignment, applies, info_out)
    contexts = contexts or ContextCache()
    values: dict[str, float | None] = {}
    errors: dict[str, str] = {}
    undefined: dict[str, str] = {}
    info_out["undefined"] = undefined
    for name, metric in metrics.items():
        try:
            result = _run_metric(name, metric, recon, info, inputs, contexts, explicit)
            if result is None:
                continue
            value, caught = result
            values[name] = _checked_value(name, value, caught)
            if values[name] is None:
                undefined[name] = "; ".join(str(w.message) for w in caught if issubclass(w.category, MetricWarning))
        except Exception as exc:  # a failing metric is recorded, never silently dropped
            values[name] = None
            errors[name] = f"{type(exc).__name__}: {exc}"
    return values, errors


@dataclass
class Scoring:
    """Everything scoring needs, the same for every scene of a run."""

    metrics: dict[str, Any]
    alignment: str
    explicit: bool
    contexts: ContextCache
    mdir: Path
    scenes_dir: Path
    scene_images: bool
    gauge: str = "trajectory"
    uses_gt_poses: bool = False


def stored_npz(mdir: Path, rec: dict[str, Any]) -> Path | None:
    """The stored full-precision reconstruction of a result record, None when it is gone."""
    rel = (rec.get("reconstruction") or {}).get("npz")
    if not rel:
        return None
    path = mdir / rel
    return path if path.is_file() else None


def load_recon(path: Path) -> Reconstruction:
    """A reconstruction from its ``.npz`` (luma, mask, optional trajectory)."""
    with np.load(path) as z:
        traj = (z["traj_t_us"], z["traj_q"]) if "traj_t_us" in z else None
        return Reconstruction(luma=z["luma"], mask=z["mask"], trajectory=traj)


def score(recon: Reconstruction, info: SceneInfo, sc: Scoring, npz_src: Path | None) -> dict[str, Any]:
    """Score a reconstruction, store its images (and its full-precision ``.npz``); the record's scoring part."""
    t0 = time.perf_counter()
    note = None
    with SceneFile(info.path) as sf:
        extra_info: dict[str, Any] = {}
        values, errors = score_reconstruction(recon, sf, info, sc.metrics, sc.alignment, sc.explicit, sc.contexts,
                                              extra_info, gauge=sc.gauge, uses_gt_poses=sc.uses_gt_poses)
        if sc.scene_images:
            note = save_scene_images(sc.scenes_dir / info.scene_id, sf, info)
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
           "alignment_fit": extra_info.get("alignment", {"mode": sc.alignment}),
           "gauge": extra_info.get("gauge", {"mode": "none", "reason": "not scored"})}
    if note:
        out["notes"] = note
    return out


def rescore(sid: str, old: dict[str, Any], path: Path, sc: Scoring, sha256: str = "") -> dict[str, Any] | None:
    """Score a stored reconstruction again; None when it (or the scene) cannot be read."""
    npz = stored_npz(sc.mdir, old)
    if npz is None or not path.is_file():
        return None
    try:
        info = scene_info(sid, path, sha256)
        recon = load_recon(npz).validated(info.pano_shape)
    except Exception:  # a damaged or foreign file: the method runs again
        return None
    scored = score(recon, info, sc, None)
    keep = {k: v for k, v in old.items() if k in ("peak_memory_mb", "memory", "returncode", "extra", "scene")}
    timings = {**(old.get("timings") or {}), "scoring_s": scored.pop("scoring_s")}
    return {"status": "ok", "error": None, **keep, **scored, "timings": timings, "rescored": True,
            "reconstructed": (old.get("provenance") or {}).get("created")}


def save_scene_images(scene_dir: Path, scene_file: Any, info: SceneInfo) -> str | None:
    """GT and event image of a scene for the leaderboard's grid; returns a note on failure.

    Written once per scene file: ``scene.json`` beside them records the scene file's sha256, and images
    made from another scene file (a regenerated or different dataset of the same name) are made again.
    """
    notes = []
    marker = scene_dir / "scene.json"
    have = read_json(marker) or {}
    if have.get("scene_sha256") != info.sha256 or have.get("events") != "signed":
        for name in ("gt.png", "events.png"):
            (scene_dir / name).unlink(missing_ok=True)
        # events.png: net polarity (signed sums, mid-grey = no change), not counts: a count image is the
        # accumulate method's picture again
        write_json(marker, {"scene_id": info.scene_id, "scene_sha256": info.sha256, "path": str(info.path.resolve()),
                            "events": "signed"})
    if info.has_gt and not (scene_dir / "gt.png").exists():
        try:
            write_png(scene_dir / "gt.png", np.asarray(scene_file.gt_luma, dtype=np.float32))
        except Exception as exc:  # images are a convenience: never fail a scene for them
            notes.append(f"gt.png: {type(exc).__name__}: {exc}")
    if info.poses != "none" and not (scene_dir / "events.png").exists():
        try:
            emap = accumulate_events(scene_file, info.pano_shape, signed=True)
            write_png(scene_dir / "events.png", normalise_event_map(emap, 99.0, signed=True))
        except Exception as exc:
            notes.append(f"events.png: {type(exc).__name__}: {exc}")
    return "; ".join(notes) or None
