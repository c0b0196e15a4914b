"""The scene-file validator (docs/FORMAT.md): every field checked, events read in blocks."""


from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import FormatError, PanoScanError
from panoscan.format._common import (
    _DISTORTION_COEFFS,
    _EVENT_DTYPES,
    _QUAT_TOL,
    CAPTURE_REQUIRED_ATTRS,
    CONTENTS,
    EVENT_FIELDS,
    REQUIRED_ATTRS,
    SCHEMA_VERSION,
    _decode_attrs,
    _MsIndexBuilder,
    _one_line,
    _open_h5,
    _plain,
)

_BLOCK = 1 << 20  # events per block when streaming through a file

@dataclasses.dataclass(frozen=True)
class Problem:
    """One defect of a file: where (file and field) and what is wrong."""

    path: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.field}: {self.message}"

    def to_dict(self) -> dict[str, str]:
        """JSON-able form."""
        return dataclasses.asdict(self)


class _Report:
    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.problems: list[Problem] = []

    def add(self, field: str, message: str) -> None:
        self.problems.append(Problem(self.path, field, message))

    def section(self, field: str, fn: Any, *args: Any) -> Any:
        """Run one check; an unexpected failure (unreadable data) becomes a problem of that field."""
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the validator reports, never crashes
            self.add(field, f"unreadable ({_one_line(exc)})")
            return None


def validate(path: str | os.PathLike[str]) -> list[Problem]:
    """Check one scene file against schema v1; returns every problem found (empty: valid).

    Every field of docs/FORMAT.md is checked (dtypes, shapes, sortedness, bounds, polarity, ms_to_idx, unit
    quaternions, calibration, ground-truth ranges, root attributes). What is required follows the root
    attribute ``content`` (:data:`CONTENTS`): a ``"scene"`` needs trajectory, ground truth and
    :data:`REQUIRED_ATTRS`; an ``"events"`` file (``panoscan simulate``) the same attributes, trajectory and
    ground truth optional; a ``"capture"`` (a real recording, ``panoscan capture``)
    :data:`CAPTURE_REQUIRED_ATTRS`, an optional trajectory with a ``trajectory_source``, no ``/gt`` and no
    ``simulator``. A real recording without ``content`` is reported once and checked as a capture. Events
    are read in blocks, so memory stays bounded whatever the file size. A file that is not a readable
    PanoScan scene gives one problem.
    """
    p = Path(path)
    rep = _Report(p)
    try:
        f = _open_h5(p)
    except FormatError as exc:
        msg = str(exc)
        rep.add("file", msg[len(str(p)) + 2:] if msg.startswith(f"{p}: ") else msg)
        return rep.problems
    try:
        if "schema_version" not in f.attrs:
            rep.add("attrs/schema_version", "missing: not a PanoScan scene file")
            return rep.problems
        v = _plain(f.attrs["schema_version"])
        if v != SCHEMA_VERSION:
            rep.add("attrs/schema_version", f"is {v!r}, expected {SCHEMA_VERSION}")
            return rep.problems
        content = rep.section("attrs/content", _content, rep, f) or "scene"
        rep.section("attrs", _check_attrs, rep, f, content)
        size = rep.section("/calibration", _check_calibration, rep, f)
        span = rep.section("/events", _check_events, rep, f, size)
        # `panoscan simulate` writes events-only files (content = "events") and `panoscan capture` real
        # captures (content = "capture"): their trajectory is optional, and they have no GT to check
        optional = content in ("events", "capture")
        if not (optional and "trajectory" not in f):
            rep.section("/trajectory", _check_trajectory, rep, f, span)
        if content == "capture":
            if "gt" in f:
                rep.add("/gt", "present in a capture (content 'capture' holds no ground truth; a scene with a "
                               "reference panorama is content 'scene')")
        elif not (optional and "gt" not in f):
            rep.section("/gt", _check_gt, rep, f)
        rep.section("/frames", _check_frames, rep, f, size)
    finally:
        f.close()
    return rep.problems


def _looks_real(attrs: dict[str, Any]) -> bool:
    src = attrs.get("source")
    return attrs.get("real") is True or (isinstance(src, dict) and str(src.get("kind", "")).lower() == "real")


def _content(rep: _Report, f: Any) -> str:
    """The file's ``content`` (an unknown or missing-but-real one is reported; then checked as its best guess)."""
    if "content" not in f.attrs:
        if _looks_real(_decode_attrs(f.attrs)):
            rep.add("attrs/content", "missing: a real recording (real = true or source kind 'real') is a capture "
                                     "file and says content = 'capture' (docs/FORMAT.md); checked as one")
            return "capture"
        return "scene"
    v = _plain(f.attrs["content"])
    if v not in CONTENTS:
        rep.add("attrs/content", f"unknown value {v!r} (known: {', '.join(CONTENTS)}); checked as 'scene'")
        return "scene"
    return str(v)


def _check_capture_attrs(rep: _Report, f: Any, attrs: dict[str, Any]) -> None:
    if "real" in attrs and attrs["real"] is not True:
        rep.add("attrs/real", f"must be true in a capture, got {attrs['real']!r}")
    src = attrs.get("source")
    if isinstance(src, dict) and "kind" in src and src["kind"] != "real":
        rep.add("attrs/source", f"kind must be 'real' in a capture, got {src['kind']!r}")
    if "simulator" in attrs:
        rep.add("attrs/simulator", "present in a capture (a real recording has no simulator parameters; the "
                                   "reference-free metrics would read them as the sensor's)")
    for k in ("calibration_source",):
        if k in attrs and (not isinstance(attrs[k], str) or not attrs[k]):
            rep.add(f"attrs/{k}", f"must be a non-empty string, got {attrs[k]!r}")
    if "t_offset_us" in attrs and (isinstance(attrs["t_offset_us"], bool) or not isinstance(attrs["t_offset_us"], int)):
        rep.add("attrs/t_offset_us", f"must be an integer (us), got {attrs['t_offset_us']!r}")
    if "pano_shape" in attrs:
        ps = attrs["pano_shape"]
        ok = (isinstance(ps, list) and len(ps) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                              for v in ps) and ps[0] > 0 and ps[1] == 2 * ps[0])
        if not ok:
            rep.add("attrs/pano_shape", f"must be [H, 2H] with H > 0, got {ps!r}")
    ts = attrs.get("trajectory_source")
    if "trajectory" in f:
        if ts is None:
            rep.add("attrs/trajectory_source", "missing: a capture's trajectory says what it is (kind, "
                                               "ground_truth)")
        elif not isinstance(ts, dict):
            rep.add("attrs/trajectory_source", f"must be a dict with kind and ground_truth, got "
                                               f"{type(ts).__name__}")
        else:
            if not isinstance(ts.get("kind"), str) or not ts.get("kind"):
                rep.add("attrs/trajectory_source", f"kind must be a non-empty string, got {ts.get('kind')!r}")
            if not isinstance(ts.get("ground_truth"), bool):
                rep.add("attrs/trajectory_source", f"ground_truth must be true or false, got "
                                                   f"{ts.get('ground_truth')!r}")
    elif ts is not None:
        rep.add("attrs/trajectory_source", "present, but the file has no /trajectory")


def _check_attrs(rep: _Report, f: Any, content: str = "scene") -> None:
    attrs = _decode_attrs(f.attrs)
    for k in (CAPTURE_REQUIRED_ATTRS if content == "capture" else REQUIRED_ATTRS):
        if k not in attrs and k != "content":  # a missing content is _content's to report
            rep.add(f"attrs/{k}", "missing")
    if content == "capture":
        _check_capture_attrs(rep, f, attrs)
    for k in ("scene_id", "split", "sensor", "panoscan_version", "git_hash", "created"):
        if k in attrs and (not isinstance(attrs[k], str) or not attrs[k]):
            rep.add(f"attrs/{k}", f"must be a non-empty string, got {attrs[k]!r}")
    if "seed" in attrs and (isinstance(attrs["seed"], bool) or not isinstance(attrs["seed"], int)
                            or attrs["seed"] < 0):
        rep.add("attrs/seed", f"must be an integer >= 0, got {attrs['seed']!r}")
    if "source" in attrs:
        src = attrs["source"]
        if not isinstance(src, dict):
            rep.add("attrs/source", f"must be a dict with kind, id, sha256, got {type(src).__name__}")
        else:
            missing = [k for k in ("kind", "id", "sha256") if k not in src]
            if missing:
                rep.add("attrs/source", f"lacks {', '.join(missing)}")
    if "simulator" in attrs and not isinstance(attrs["simulator"], dict):
        rep.add("attrs/simulator", f"must be a dict of the drawn simulator parameters, got "
                                   f"{type(attrs['simulator']).__name__}")


def _check_calibration(rep: _Report, f: Any) -> tuple[int, int] | None:
    cal = f.get("calibration")
    if cal is None:
        rep.add("/calibration", "missing group")
        return None
    a = cal.attrs
    size: list[int] = []
    for k in ("width", "height"):
        if k not in a:
            rep.add(f"/calibration.{k}", "missing")
            continue
        v = _plain(a[k])
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 65535:
            rep.add(f"/calibration.{k}", f"must be an integer in 1..65535, got {v!r}")
        else:
            size.append(v)
    if "K" not in a:
        rep.add("/calibration.K", "missing")
    else:
        K = np.asarray(a["K"])
        if K.shape != (3, 3) or K.dtype.kind not in "fiu" or not np.all(np.isfinite(K)):
            rep.add("/calibration.K", f"must be a finite 3 x 3 matrix, got {K.dtype} {K.shape}")
        elif K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            rep.add("/calibration.K", f"not an intrinsic matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    model = _plain(a["distortion"]) if "distortion" in a else None
    if model is None:
        rep.add("/calibration.distortion", "missing")
    elif model not in _DISTORTION_COEFFS:
        rep.add("/calibration.distortion", f"unknown model {model!r} (known: {', '.join(_DISTORTION_COEFFS)})")
    if "dist_coeffs" not in a:
        rep.add("/calibration.dist_coeffs", "missing")
    else:
        c = np.atleast_1d(np.asarray(a["dist_coeffs"]))
        if c.ndim != 1 or (c.size and (c.dtype.kind not in "fiu" or not np.all(np.isfinite(c)))):
            rep.add("/calibration.dist_coeffs", f"must be finite numbers, got {c.dtype} {c.shape}")
        elif model in _DISTORTION_COEFFS and c.size not in _DISTORTION_COEFFS[model] and not (
                model == "none" and not np.any(c)):
            rep.add("/calibration.dist_coeffs", f"{model!r} takes {' or '.join(map(str, _DISTORTION_COEFFS[model]))} "
                                                f"coefficients, got {c.size}")
    if len(size) == 2 and not any(pr.field.startswith("/calibration") for pr in rep.problems):
        try:
            from panoscan.geometry import Camera
        except ImportError:  # pragma: no cover - geometry is part of the core
            Camera = None
        if Camera is not None:
            try:
                Camera.from_dict({"width": size[0], "height": size[1], "K": np.asarray(a["K"]).tolist(),
                                  "distortion": model, "dist_coeffs": np.atleast_1d(a["dist_coeffs"]).tolist()})
            except PanoScanError as exc:
                rep.add("/calibration", f"not a valid camera: {exc}")
    return (size[0], size[1]) if len(size) == 2 else None


def _check_events(rep: _Report, f: Any, size: tuple[int, int] | None) -> tuple[int, int] | None:
    g = f.get("events")
    if g is None:
        rep.add("/events", "missing group")
        return None
    ok = True
    ds = {}
    for k in EVENT_FIELDS:
        if k not in g:
            rep.add(f"/events/{k}", "missing")
            ok = False
            continue
        d = g[k]
        ds[k] = d
        if d.ndim != 1:
            rep.add(f"/events/{k}", f"must be 1-D, got shape {d.shape}")
            ok = False
        if d.dtype != _EVENT_DTYPES[k]:
            rep.add(f"/events/{k}", f"dtype {d.dtype}, expected {_EVENT_DTYPES[k]}")
    if not ok:
        return None
    lens = {k: int(d.shape[0]) for k, d in ds.items()}
    if len(set(lens.values())) != 1:
        rep.add("/events", f"fields differ in length: {lens}")
        return None
    n = lens["t"]
    w, h = size if size is not None else (None, None)
    ms = _MsIndexBuilder()
    sorted_ok = True
    bad = {"t_order": None, "t_neg": None, "x": None, "y": None, "p": None}
    counts = dict.fromkeys(bad, 0)
    t_prev = None
    first = last = None
    for i in range(0, n, _BLOCK):
        j = min(n, i + _BLOCK)
        t = np.asarray(ds["t"][i:j], dtype=np.int64)
        if first is None and t.size:
            first = int(t[0])
        last = int(t[-1]) if t.size else last
        dec = np.flatnonzero(np.diff(t) < 0) + 1
        if t_prev is not None and t.size and t[0] < t_prev:
            dec = np.concatenate([[0], dec])
        if dec.size:
            counts["t_order"] += int(dec.size)
            bad["t_order"] = bad["t_order"] if bad["t_order"] is not None else i + int(dec[0])
            sorted_ok = False
        neg = np.flatnonzero(t < 0)
        if neg.size:
            counts["t_neg"] += int(neg.size)
            bad["t_neg"] = bad["t_neg"] if bad["t_neg"] is not None else i + int(neg[0])
        if sorted_ok and not neg.size:
            ms.add(t)
        t_prev = int(t[-1]) if t.size else t_prev
        for k, lim in (("x", w), ("y", h)):
            a = np.asarray(ds[k][i:j])
            if lim is not None:
                out = np.flatnonzero(a >= lim)
                if out.size:
                    counts[k] += int(out.size)
                    bad[k] = bad[k] if bad[k] is not None else i + int(out[0])
        pp = np.asarray(ds["p"][i:j])
        out = np.flatnonzero((pp != 1) & (pp != -1))
        if out.size:
            counts["p"] += int(out.size)
            bad["p"] = bad["p"] if bad["p"] is not None else (i + int(out[0]), int(pp[out[0]]))
    if bad["t_order"] is not None:
        rep.add("/events/t", f"not sorted: {counts['t_order']} decrease(s), first at index {bad['t_order']}")
    if bad["t_neg"] is not None:
        rep.add("/events/t", f"{counts['t_neg']} negative time(s), first at index {bad['t_neg']}")
    for k, dim, lim in (("x", "width", w), ("y", "height", h)):
        if bad[k] is not None:
            rep.add(f"/events/{k}", f"{counts[k]} value(s) >= the sensor {dim} {lim}, first at index {bad[k]}")
    if bad["p"] is not None:
        idx, val = bad["p"]
        rep.add("/events/p", f"{counts['p']} polarity value(s) not in {{-1, +1}}, first at index {idx} ({val})")
    _check_ms_to_idx(rep, g, n, ms if sorted_ok and bad["t_neg"] is None else None)
    return (first, last) if first is not None else None


def _check_ms_to_idx(rep: _Report, g: Any, n: int, ms: _MsIndexBuilder | None) -> None:
    field = "/events/ms_to_idx"
    if "ms_to_idx" not in g:
        rep.add(field, "missing")
        return
    d = g["ms_to_idx"]
    if d.ndim != 1 or d.dtype.kind not in "iu":
        rep.add(field, f"must be a 1-D integer array, got {d.dtype} {d.shape}")
        return
    stored = np.asarray(d[:], dtype=np.int64)
    if stored.size > 1 and np.any(np.diff(stored) < 0):
        rep.add(field, "not monotone")
    if stored.size and (stored.min() < 0 or stored.max() > n):
        rep.add(field, f"values outside 0..{n}")
    if ms is None:
        if n:
            rep.add(field, "not checked against t (t is not sorted or has negative times)")
        return
    want = ms.finish()
    if n == 0 and not np.any(stored):
        return
    if stored.shape != want.shape:
        rep.add(field, f"length {stored.shape[0]}, expected {want.shape[0]} (ceil(t_last / 1000) + 1)")
        return
    wrong = np.flatnonzero(stored != want)
    if wrong.size:
        k = int(wrong[0])
        rep.add(field, f"{wrong.size} wrong entr{'y' if wrong.size == 1 else 'ies'}, first ms {k}: "
                       f"{int(stored[k])}, expected {int(want[k])}")


def _check_trajectory(rep: _Report, f: Any, span: tuple[int, int] | None) -> None:
    g = f.get("trajectory")
    if g is None:
        rep.add("/trajectory", "missing group")
        return
    if "t" not in g:
        rep.add("/trajectory/t", "missing")
    if "q" not in g:
        rep.add("/trajectory/q", "missing")
    if "t" not in g or "q" not in g:
        return
    t, q = g["t"], g["q"]
    if t.dtype != np.int64 or t.ndim != 1:
        rep.add("/trajectory/t", f"must be 1-D int64 (us), got {t.dtype} {t.shape}")
        return
    tt = t[:]
    if tt.size == 0:
        rep.add("/trajectory/t", "empty")
        return
    if tt.size > 1 and np.any(np.diff(tt) <= 0):
        rep.add("/trajectory/t", "not strictly increasing")
    elif tt.size > 1 and int(np.max(np.diff(tt))) > 1000:
        rep.add("/trajectory/t", f"sampled below 1 kHz (largest gap {int(np.max(np.diff(tt)))} us)")
    if q.shape != (tt.size, 4) or q.dtype.kind != "f":
        rep.add("/trajectory/q", f"must be float {tt.size} x 4, got {q.dtype} {q.shape}")
        return
    if q.dtype != np.float64:
        rep.add("/trajectory/q", f"dtype {q.dtype}, expected float64")
    qq = np.asarray(q[:], dtype=np.float64)
    if not np.all(np.isfinite(qq)):
        rep.add("/trajectory/q", "non-finite values")
        return
    err = np.abs(np.linalg.norm(qq, axis=1) - 1.0)
    if err.max() > _QUAT_TOL:
        rep.add("/trajectory/q", f"{int(np.count_nonzero(err > _QUAT_TOL))} non-unit quaternion(s) "
                                 f"(|norm - 1| up to {err.max():.3g}, allowed {_QUAT_TOL}), first at index "
                                 f"{int(np.argmax(err > _QUAT_TOL))}")
    if span is not None and (int(tt[0]) > span[0] + 1000 or int(tt[-1]) < span[1] - 1000):
        rep.add("/trajectory/t", f"covers [{int(tt[0])}, {int(tt[-1])}] us, not the events' "
                                 f"[{span[0]}, {span[1]}] us")


def _check_gt(rep: _Report, f: Any) -> None:
    g = f.get("gt")
    if g is None:
        rep.add("/gt", "missing group")
        return
    shape = None
    if "luma" not in g:
        rep.add("/gt/luma", "missing")
    else:
        d = g["luma"]
        shape = d.shape
        if d.dtype != np.float32:
            rep.add("/gt/luma", f"dtype {d.dtype}, expected float32")
        if d.ndim != 2 or d.shape[1] != 2 * d.shape[0] or d.shape[0] == 0:
            rep.add("/gt/luma", f"shape {d.shape}, expected H x W with W = 2H")
        if d.dtype.kind == "f":
            a = d[()]
            if not np.all(np.isfinite(a)):
                rep.add("/gt/luma", "non-finite values")
            elif a.size and (a.min() < 0 or a.max() > 1):
                rep.add("/gt/luma", f"values in [{a.min():.4g}, {a.max():.4g}], expected [0, 1]")
    if "mask" not in g:
        rep.add("/gt/mask", "missing")
    else:
        d = g["mask"]
        if d.dtype != np.uint8:
            rep.add("/gt/mask", f"dtype {d.dtype}, expected uint8")
        if shape is not None and d.shape != shape:
            rep.add("/gt/mask", f"shape {d.shape} differs from /gt/luma {shape}")
        if d.dtype.kind in "biuf":
            a = d[()]
            badv = np.unique(a[(a != 0) & (a != 1)])
            if badv.size:
                rep.add("/gt/mask", f"values {badv[:5].tolist()} not in {{0, 1}}")
    if "linear" in g:
        d = g["linear"]
        if d.dtype != np.float32:
            rep.add("/gt/linear", f"dtype {d.dtype}, expected float32")
        if shape is not None and d.shape != shape:
            rep.add("/gt/linear", f"shape {d.shape} differs from /gt/luma {shape}")
        if d.dtype.kind == "f":
            a = d[()]
            if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
                rep.add("/gt/linear", "values must be finite and >= 0")
    if "y_white" not in g.attrs:
        rep.add("/gt.y_white", "missing")
    else:
        y = _plain(g.attrs["y_white"])
        if not isinstance(y, (int, float)) or not (math.isfinite(y) and y > 0):
            rep.add("/gt.y_white", f"must be a positive number, got {y!r}")


def _check_frames(rep: _Report, f: Any, size: tuple[int, int] | None) -> None:
    has_f, has_t = "frames" in f, "frames_t" in f
    if not has_f and not has_t:
        return
    if has_f != has_t:
        rep.add("/frames" if not has_f else "/frames_t", "missing (frames and frames_t go together)")
        return
    d, dt = f["frames"], f["frames_t"]
    if d.ndim != 3 or (size is not None and d.shape[1:] != (size[1], size[0])):
        rep.add("/frames", f"shape {d.shape}, expected [T, height, width]")
    if d.dtype != np.float32:
        rep.add("/frames", f"dtype {d.dtype}, expected float32")
    if dt.ndim != 1 or dt.dtype != np.int64 or dt.shape[0] != d.shape[0]:
        rep.add("/frames_t", f"must be int64 [{d.shape[0]}], got {dt.dtype} {dt.shape}")
    else:
        t = dt[:]
        if t.size > 1 and np.any(np.diff(t) <= 0):
            rep.add("/frames_t", "not strictly increasing")
    if d.ndim == 3 and d.dtype.kind == "f":
        step = max(1, (64 << 20) // max(1, d.shape[1] * d.shape[2] * 4))
        for i in range(0, d.shape[0], step):
            a = d[i:i + step]
            if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
                rep.add("/frames", f"non-finite or negative values in frames {i}..{i + a.shape[0] - 1}")
                break
