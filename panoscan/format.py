"""The scene file, schema version 1 (docs/FORMAT.md): a streaming writer, a lazy reader and a validator.

One HDF5 file per scene::

    /events/x (u2), /events/y (u2), /events/t (i8, us), /events/p (i1, +-1)   1-D, chunked, compressed
    /events/ms_to_idx (i8)       ms_to_idx[k] = index of the first event with t >= k * 1000 us,
                                 k = 0 .. ceil(t_last / 1000) (the DSEC convention; t >= 0)
    /trajectory/t (i8 us), /trajectory/q (N x 4 f8, w x y z, camera-to-world)
    /calibration (attrs)         width, height, K (3 x 3), distortion, dist_coeffs
    /gt/luma (H x 2H f4 in [0, 1]), /gt/mask (H x 2H u1 in {0, 1}), /gt/linear (optional); attr y_white
    /frames (T x h x w f4), /frames_t (T i8)  optional
    root attrs                   schema_version, scene_id, split, seed, source, sensor, scan, simulator,
                                 renderer, panoscan_version, git_hash, created (+ versions, machine, ...)
                                 content: "scene" (default), "events" (simulate) or "capture" (a real
                                 recording: no /gt, optional trajectory; CAPTURE_REQUIRED_ATTRS)

Dict, list and tuple attribute values are stored as JSON strings (their keys listed in the root attribute
``_json_attrs``) and decoded by the reader.

Event filters (measured by ``tests/perf/perf_format.py``): x, y and p use HDF5's scale-offset filter
(lossless integer bit packing per chunk), p and t add shuffle + deflate level 1. These are filters of the
HDF5 library itself (no plugin, no h5py-only LZF), so any HDF5 reader opens the files; ``compression="gzip"``
uses shuffle + deflate only (for readers without scale-offset, e.g. pure-Python ones), ``"none"`` nothing.

The writer keeps at most one chunk of events in memory and builds ``ms_to_idx`` as the events stream in;
the file is written as ``<name>.partial`` and renamed when complete, so a half-written scene never looks
complete. The validator reads the events in blocks, so its memory is bounded too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import FormatError, PanoScanError
from panoscan.events import EVENT_DTYPE

__all__ = ["SCHEMA_VERSION", "REQUIRED_ATTRS", "CAPTURE_REQUIRED_ATTRS", "CONTENTS", "COMPRESSION_PRESETS",
           "SceneWriter", "Scene", "Problem", "validate", "file_sha256", "build_ms_to_idx"]

#: Version of the layout above; readers refuse other versions.
SCHEMA_VERSION = 1

#: Root attributes every complete scene file carries.
REQUIRED_ATTRS: tuple[str, ...] = ("schema_version", "scene_id", "split", "seed", "source", "sensor", "scan",
                                   "simulator", "renderer", "panoscan_version", "git_hash", "created")

#: Values of the root attribute ``content`` (absent: ``"scene"``): a generated scene (events, trajectory,
#: ground truth), ``panoscan simulate``'s events-only file, or a real capture (``panoscan capture``: events,
#: calibration, optional trajectory; no ground truth, no simulator parameters).
CONTENTS: tuple[str, ...] = ("scene", "events", "capture")

#: Root attributes every capture file (``content = "capture"``) carries.
CAPTURE_REQUIRED_ATTRS: tuple[str, ...] = ("schema_version", "scene_id", "split", "content", "real", "source",
                                           "sensor", "calibration_source", "pano_shape", "t_offset_us",
                                           "panoscan_version", "git_hash", "created")

#: Event fields and their on-disk dtypes (the layout is fixed by docs/FORMAT.md).
EVENT_FIELDS: tuple[str, ...] = ("x", "y", "t", "p")
_EVENT_DTYPES = {name: np.dtype(EVENT_DTYPE[name]) for name in EVENT_FIELDS}

_GZIP1 = {"shuffle": True, "compression": "gzip", "compression_opts": 1}
#: Filter settings per event field for each ``compression`` name of :class:`SceneWriter`.
COMPRESSION_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "default": {"x": {"scaleoffset": 0}, "y": {"scaleoffset": 0}, "t": dict(_GZIP1),
                "p": {"scaleoffset": 0, "compression": "gzip", "compression_opts": 1}},
    "gzip": {"x": dict(_GZIP1), "y": dict(_GZIP1), "t": dict(_GZIP1), "p": dict(_GZIP1)},
    "none": {"x": {}, "y": {}, "t": {}, "p": {}},
}
_SMALL = {"shuffle": True, "compression": "gzip", "compression_opts": 4}

#: Attributes the writer sets itself (provenance); set_attrs may not override them.
_RESERVED = ("schema_version", "panoscan_version", "git_hash", "created", "versions", "machine", "_json_attrs")
_DISTORTION_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}
_QUAT_TOL = 1e-6
_BLOCK = 1 << 20  # events per block when streaming through a file (validate, info)
_READ_CACHE = 4 << 20  # HDF5 chunk cache per dataset for readers (several chunks of t)


# ---------------------------------------------------------------------------------------------------------
# ms_to_idx
class _MsIndexBuilder:
    """Builds ``ms_to_idx`` from sorted time blocks, one block at a time (memory ~ duration in ms)."""

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []
        self._next_k = 0  # entries 0 .. _next_k - 1 are known
        self.n = 0
        self.t_last: int | None = None

    def add(self, t: np.ndarray) -> None:
        """Feed the next block of times (sorted, none before the previous block's last, all >= 0)."""
        if t.size:
            k_hi = int(t[-1]) // 1000  # every boundary k * 1000 <= t_last has its first event in view
            if k_hi >= self._next_k:
                bounds = np.arange(self._next_k, k_hi + 1, dtype=np.int64) * 1000
                self._parts.append(self.n + np.searchsorted(t, bounds, side="left").astype(np.int64))
                self._next_k = k_hi + 1
            self.t_last = int(t[-1])
        self.n += int(t.size)

    def finish(self) -> np.ndarray:
        """The complete index (empty when no events were fed)."""
        if self.t_last is None:
            return np.zeros(0, dtype=np.int64)
        k_end = -(-self.t_last // 1000)
        parts = list(self._parts)
        if k_end >= self._next_k:
            parts.append(np.full(k_end - self._next_k + 1, self.n, dtype=np.int64))
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def build_ms_to_idx(t_us: np.ndarray) -> np.ndarray:
    """``ms_to_idx`` of a whole sorted time array (index of the first event with ``t >= k * 1000``)."""
    b = _MsIndexBuilder()
    b.add(np.asarray(t_us, dtype=np.int64))
    return b.finish()


# ---------------------------------------------------------------------------------------------------------
# attributes
def _encode_attr(key: str, value: Any) -> tuple[Any, bool]:
    """(value to store, whether it is JSON-encoded)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool) or isinstance(value, float) or isinstance(value, str):
        return value, False
    if isinstance(value, int):
        if -(2 ** 63) <= value < 2 ** 63:
            return value, False
        return json.dumps(value), True
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if value is None or isinstance(value, (dict, list, tuple)):
        try:
            return json.dumps(value, default=_json_default, allow_nan=True), True
        except (TypeError, ValueError) as exc:
            raise PanoScanError(f"scene attribute {key!r} is not JSON-serialisable: {exc}") from None
    raise PanoScanError(f"scene attribute {key!r} has type {type(value).__name__}; "
                        "expected str, int, float, bool, None, list or dict")


def _create(parent: Any, name: str, **kwargs: Any) -> Any:
    """``parent.create_dataset(name, **kwargs)`` with an explicit fill value of 0, flushed when given data.

    The fill value: HDF5 then initialises each chunk it allocates, so the part of a partial (last or edge)
    chunk beyond the extent holds zeros, not whatever the process's memory held - which made whole files
    differ now and then between processes with equal content. The flush: see :func:`_written`.
    """
    ds = parent.create_dataset(name, fillvalue=0, **kwargs)
    return _written(ds) if "data" in kwargs else ds


def _written(ds: Any) -> Any:
    """Flush a dataset just written: its cached chunks get their file space now, in write order.

    Otherwise HDF5 allocates them when they leave the chunk cache, which for a dataset written once is
    when its last h5py object closes: a moment that depends on what keeps the object alive. A Dask
    worker did keep some alive longer than the main process, and the same scene then had other bytes
    (gt/mask's object header before gt/luma's chunks instead of after).
    """
    ds.flush()
    return ds


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _decode_attrs(h5attrs: Any) -> dict[str, Any]:
    raw = {k: h5attrs[k] for k in h5attrs.keys()}
    json_keys: list[str] = []
    if "_json_attrs" in raw:
        try:
            json_keys = list(json.loads(_plain(raw.pop("_json_attrs"))))
        except (TypeError, ValueError):
            json_keys = []
    out: dict[str, Any] = {}
    for k, v in raw.items():
        v = _plain(v)
        if k in json_keys and isinstance(v, str):
            try:
                v = json.loads(v)
            except ValueError:
                pass
        out[k] = v
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ---------------------------------------------------------------------------------------------------------
# writer
class SceneWriter:
    """Streams one scene into ``path`` (written as ``<path>.partial``, renamed into place by :meth:`close`).

    Events arrive in chunks of any size through :meth:`write_events`; they are checked, buffered up to
    ``chunk_events`` and written one HDF5 chunk at a time, so memory stays bounded whatever the event count.
    ``ms_to_idx`` is built as the events stream in. Used as a context manager, the scene is closed (renamed
    into place) on success and aborted (partial file removed) on an exception; an existing file at ``path``
    is only replaced once the new one is complete.

    Args:
        path: the final file name (its folder must exist).
        width: sensor width in pixels (events need ``x < width``).
        height: sensor height in pixels (events need ``y < height``).
        chunk_events: events per HDF5 chunk (and per write).
        compression: a key of :data:`COMPRESSION_PRESETS`.
    """

    def __init__(self, path: str | os.PathLike[str], *, width: int, height: int,
                 chunk_events: int = 1 << 16, compression: str = "default") -> None:
        import h5py

        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        for name, val in (("width", width), ("height", height), ("chunk_events", chunk_events)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or int(val) <= 0:
                raise PanoScanError(f"SceneWriter {name} must be a positive integer, got {val!r}")
        if int(width) > 65535 or int(height) > 65535:
            raise PanoScanError(f"sensor {width} x {height} does not fit uint16 pixel coordinates")
        if compression not in COMPRESSION_PRESETS:
            from panoscan.errors import unknown_name

            raise unknown_name("compression", compression, list(COMPRESSION_PRESETS))
        if not self.path.parent.is_dir():
            raise PanoScanError(f"{self.path}: folder {self.path.parent} does not exist")
        if self.path.is_dir():
            raise PanoScanError(f"{self.path}: is a folder, expected a scene file name")
        self.width, self.height = int(width), int(height)
        self.chunk_events = int(chunk_events)
        self.compression = compression
        self._attrs: dict[str, Any] = {}
        self._done = False
        self._aborted = False
        self._final: Path | None = None
        self._n = 0  # events written to the file
        self._fill = 0  # events in the buffer
        self._t_last = -1
        self._ms = _MsIndexBuilder()
        self._buf = {k: np.empty(self.chunk_events, dtype=dt) for k, dt in _EVENT_DTYPES.items()}
        try:
            self._f = h5py.File(self.partial_path, "w", libver=("v108", "v108"))
        except OSError as exc:
            raise PanoScanError(f"{self.partial_path}: cannot create ({_one_line(exc)})") from None
        try:
            self._f.attrs["schema_version"] = SCHEMA_VERSION
            cal = self._f.create_group("calibration")
            cal.attrs["width"] = self.width
            cal.attrs["height"] = self.height
            ev = self._f.create_group("events")
            ev.attrs["t_unit"] = "us"
            self._ds = {}
            for k, dt in _EVENT_DTYPES.items():
                self._ds[k] = _create(ev, k, shape=(0,), maxshape=(None,), dtype=dt,
                                      chunks=(self.chunk_events,), **COMPRESSION_PRESETS[compression][k])
        except BaseException:
            self.abort()
            raise

    # -- context manager -------------------------------------------------------------------------------
    def __enter__(self) -> SceneWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._aborted:
            self.close()

    def __repr__(self) -> str:
        state = "closed" if self._done else "open"
        return f"SceneWriter({str(self.path)!r}, {self.width}x{self.height}, events={self.num_events}, {state})"

    @property
    def num_events(self) -> int:
        """Events accepted so far (written or buffered)."""
        return self._n + self._fill

    def _check_open(self) -> None:
        if self._done:
            raise PanoScanError(f"{self.path}: the scene writer is already closed")

    # -- events ----------------------------------------------------------------------------------------
    def write_events(self, ev: Any) -> None:
        """Append a chunk of events (any length; sorted by t, none before the previous chunk's last event).

        Args:
            ev: a structured array with fields x, y, t, p (integers), or an object with those attributes.

        Raises:
            PanoScanError: a missing or non-integer field, unsorted t, t before the last written event or
                negative, a polarity other than -1/+1, or x/y outside the sensor. Nothing of the chunk is
                written then.
        """
        self._check_open()
        fields = self._event_fields(ev)
        n = fields["t"].shape[0]
        if n == 0:
            return
        self._check_chunk(fields)
        self._ms.add(fields["t"])
        self._t_last = int(fields["t"][-1])
        C = self.chunk_events
        i = 0
        while i < n:
            if self._fill == 0 and n - i >= C:  # whole chunks go straight to the file
                k = (n - i) // C * C
                self._write_block({f: a[i:i + k] for f, a in fields.items()})
                i += k
                continue
            take = min(C - self._fill, n - i)
            for f, a in fields.items():
                self._buf[f][self._fill:self._fill + take] = a[i:i + take]
            self._fill += take
            i += take
            if self._fill == C:
                self._flush()

    def _event_fields(self, ev: Any) -> dict[str, np.ndarray]:
        names = getattr(getattr(ev, "dtype", None), "names", None)
        out = {}
        for f in EVENT_FIELDS:
            try:
                a = ev[f] if names is not None else getattr(ev, f)
            except (KeyError, ValueError, AttributeError):
                raise PanoScanError(f"{self.path}: events need fields x, y, t, p; missing {f!r}") from None
            a = np.asarray(a)
            if a.ndim != 1:
                raise PanoScanError(f"{self.path}: event field {f!r} must be 1-D, got shape {a.shape}")
            if a.dtype.kind not in "iu":
                raise PanoScanError(f"{self.path}: event field {f!r} must be integer, got dtype {a.dtype}")
            out[f] = a.astype(np.int64) if f == "t" and a.dtype != np.int64 else a
        lens = {f: a.shape[0] for f, a in out.items()}
        if len(set(lens.values())) != 1:
            raise PanoScanError(f"{self.path}: event fields differ in length: {lens}")
        return out

    def _check_chunk(self, fields: dict[str, np.ndarray]) -> None:
        t, x, y, p = fields["t"], fields["x"], fields["y"], fields["p"]
        where = f"{self.path}: events {self.num_events}..{self.num_events + t.shape[0] - 1}"
        if t.shape[0] > 1:
            d = np.diff(t)
            if d.min() < 0:
                i = int(np.argmax(d < 0))
                raise PanoScanError(f"{where}: t not sorted (t[{i}] = {int(t[i])} > t[{i + 1}] = {int(t[i + 1])})")
        if int(t[0]) < 0:
            raise PanoScanError(f"{where}: t must be >= 0 us, got {int(t[0])}")
        if int(t[0]) < self._t_last:
            raise PanoScanError(f"{where}: t = {int(t[0])} is before the last written event (t = {self._t_last})")
        if int(t[-1]) > np.iinfo(np.int64).max // 2:
            raise PanoScanError(f"{where}: t = {int(t[-1])} us is out of range")
        pmin, pmax = int(p.min()), int(p.max())
        if pmin < -1 or pmax > 1 or np.any(p == 0):
            bad = np.unique(p[(p != 1) & (p != -1)])[:5].tolist()
            raise PanoScanError(f"{where}: polarity must be -1 or +1, got {bad}")
        for name, a, lim, dim in (("x", x, self.width, "width"), ("y", y, self.height, "height")):
            lo, hi = int(a.min()), int(a.max())
            if lo < 0 or hi >= lim:
                bad = lo if lo < 0 else hi
                raise PanoScanError(f"{where}: {name} = {bad} outside the sensor (0 <= {name} < {dim} {lim})")

    def _write_block(self, block: dict[str, np.ndarray]) -> None:
        k = block["t"].shape[0]
        n0 = self._n
        for f, ds in self._ds.items():
            ds.resize((n0 + k,))
            ds[n0:n0 + k] = block[f] if block[f].dtype == ds.dtype else block[f].astype(ds.dtype)
        self._n += k

    def _flush(self) -> None:
        if self._fill:
            self._write_block({f: b[:self._fill] for f, b in self._buf.items()})
            self._fill = 0

    # -- the rest of the scene -------------------------------------------------------------------------
    def write_trajectory(self, t_us: np.ndarray, q: np.ndarray) -> None:
        """Write the camera-to-world trajectory: t_us int [N] strictly increasing, q [N, 4] unit (w, x, y, z).

        Raises:
            PanoScanError: wrong shapes, non-integer or non-increasing times, non-finite or non-unit q,
                or a trajectory already written.
        """
        self._check_open()
        if "trajectory" in self._f:
            raise PanoScanError(f"{self.path}: trajectory already written")
        t = np.asarray(t_us)
        qq = np.asarray(q, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 1 or t.dtype.kind not in "iu":
            raise PanoScanError(f"{self.path}: trajectory t must be a non-empty 1-D integer array (us), "
                                f"got {t.dtype} {t.shape}")
        if qq.shape != (t.shape[0], 4):
            raise PanoScanError(f"{self.path}: trajectory q must have shape ({t.shape[0]}, 4), got {qq.shape}")
        if t.shape[0] > 1 and np.any(np.diff(t) <= 0):
            raise PanoScanError(f"{self.path}: trajectory t must be strictly increasing")
        if not np.all(np.isfinite(qq)):
            raise PanoScanError(f"{self.path}: trajectory q has non-finite values")
        err = float(np.max(np.abs(np.linalg.norm(qq, axis=1) - 1.0)))
        if err > _QUAT_TOL:
            raise PanoScanError(f"{self.path}: trajectory q must be unit quaternions (|norm - 1| up to {err:.3g}, "
                                f"allowed {_QUAT_TOL})")
        g = self._f.create_group("trajectory")
        _create(g, "t", data=t.astype(np.int64), chunks=True, **_SMALL)
        _create(g, "q", data=qq, chunks=True, **_SMALL)

    def write_calibration(self, camera: Any) -> None:
        """Write the camera (a :class:`panoscan.geometry.Camera`) as attributes of ``/calibration``.

        Raises:
            PanoScanError: the camera's size differs from the writer's width/height, or K is not 3 x 3.
        """
        self._check_open()
        w, h = int(camera.width), int(camera.height)
        if (w, h) != (self.width, self.height):
            raise PanoScanError(f"{self.path}: camera is {w} x {h}, the writer was opened for "
                                f"{self.width} x {self.height}")
        K = np.asarray(camera.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise PanoScanError(f"{self.path}: camera K must be a finite 3 x 3 matrix, got shape {K.shape}")
        cal = self._f["calibration"]
        cal.attrs["K"] = K
        cal.attrs["distortion"] = str(camera.distortion)
        cal.attrs["dist_coeffs"] = np.asarray(tuple(camera.dist_coeffs), dtype=np.float64)

    def write_gt(self, luma: np.ndarray, mask: np.ndarray, *, linear: np.ndarray | None = None,
                 y_white: float = 1.0) -> None:
        """Write the ground truth: luma H x 2H float in [0, 1], mask H x 2H in {0, 1}, optional linear.

        Raises:
            PanoScanError: shapes not H x 2H or not equal, values out of range, non-finite values, a
                non-positive y_white, or ground truth already written.
        """
        self._check_open()
        if "gt" in self._f:
            raise PanoScanError(f"{self.path}: ground truth already written")
        lu = np.asarray(luma)
        mk = np.asarray(mask)
        if lu.ndim != 2 or lu.shape[1] != 2 * lu.shape[0] or lu.shape[0] == 0:
            raise PanoScanError(f"{self.path}: gt luma must be H x 2H, got shape {lu.shape}")
        if lu.dtype.kind != "f" or not np.all(np.isfinite(lu)) or lu.min() < 0 or lu.max() > 1:
            raise PanoScanError(f"{self.path}: gt luma must be finite floats in [0, 1]")
        if mk.shape != lu.shape:
            raise PanoScanError(f"{self.path}: gt mask shape {mk.shape} differs from luma {lu.shape}")
        if mk.dtype.kind not in "biu" or not np.all((mk == 0) | (mk == 1)):
            raise PanoScanError(f"{self.path}: gt mask must hold 0/1 (or bool) values")
        y_white = float(y_white)
        if not (math.isfinite(y_white) and y_white > 0):
            raise PanoScanError(f"{self.path}: y_white must be a positive number, got {y_white}")
        g = self._f.create_group("gt")
        g.attrs["y_white"] = y_white
        _create(g, "luma", data=lu.astype(np.float32), chunks=True, **_SMALL)
        _create(g, "mask", data=mk.astype(np.uint8), chunks=True, **_SMALL)
        if linear is not None:
            li = np.asarray(linear)
            if li.shape != lu.shape or li.dtype.kind != "f" or not np.all(np.isfinite(li)) or li.min() < 0:
                raise PanoScanError(f"{self.path}: gt linear must be finite floats >= 0 of shape {lu.shape}")
            _create(g, "linear", data=li.astype(np.float32), chunks=True, **_SMALL)

    def append_frames(self, frames: np.ndarray, t_us: np.ndarray) -> None:
        """Append rendered frames [T, height, width] (linear, float) at times t_us [T] (increasing).

        Raises:
            PanoScanError: wrong shapes, non-finite values, or times not after the previous frames'.
        """
        self._check_open()
        fr = np.asarray(frames)
        t = np.asarray(t_us)
        if fr.ndim == 2:
            fr = fr[None]
        if t.ndim == 0:
            t = t[None]
        if fr.ndim != 3 or fr.shape[1:] != (self.height, self.width):
            raise PanoScanError(f"{self.path}: frames must be [T, {self.height}, {self.width}], got {fr.shape}")
        if t.shape != (fr.shape[0],) or t.dtype.kind not in "iu":
            raise PanoScanError(f"{self.path}: frame times must be {fr.shape[0]} integers (us), got {t.dtype} "
                                f"{t.shape}")
        if fr.dtype.kind != "f" or not np.all(np.isfinite(fr)):
            raise PanoScanError(f"{self.path}: frames must be finite floats")
        if t.shape[0] == 0:
            return
        if "frames" not in self._f:
            _create(self._f, "frames", shape=(0, self.height, self.width), dtype=np.float32,
                    maxshape=(None, self.height, self.width), chunks=(1, self.height, self.width), **_GZIP1)
            _create(self._f, "frames_t", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(4096,), **_SMALL)
        dsf, dst = self._f["frames"], self._f["frames_t"]
        prev = int(dst[-1]) if dst.shape[0] else None
        if np.any(np.diff(t) <= 0) or (prev is not None and int(t[0]) <= prev):
            raise PanoScanError(f"{self.path}: frame times must be strictly increasing")
        n0 = dsf.shape[0]
        dsf.resize((n0 + fr.shape[0], self.height, self.width))
        dsf[n0:] = fr.astype(np.float32, copy=False)
        dst.resize((n0 + t.shape[0],))
        dst[n0:] = t.astype(np.int64)
        _written(dsf)
        _written(dst)

    def set_attrs(self, **attrs: Any) -> None:
        """Set root attributes (written on close; later calls override earlier ones).

        Dicts, lists, tuples and None are stored as JSON strings and decoded by :class:`Scene`.

        Raises:
            PanoScanError: a reserved provenance key, or a value that cannot be stored.
        """
        self._check_open()
        for k, v in attrs.items():
            if k in _RESERVED:
                raise PanoScanError(f"scene attribute {k!r} is set by the writer itself "
                                    f"(reserved: {', '.join(_RESERVED)})")
            _encode_attr(k, v)
            self._attrs[k] = v

    # -- finishing -------------------------------------------------------------------------------------
    def close(self) -> Path:
        """Flush, write ms_to_idx and provenance, close and rename into place; returns the final path."""
        if self._done:
            if self._final is None:
                raise PanoScanError(f"{self.path}: the scene writer was aborted")
            return self._final
        try:
            from panoscan.provenance import provenance

            self._flush()
            ms = self._ms.finish()
            _create(self._f["events"], "ms_to_idx", data=ms, chunks=(max(1, min(len(ms), 1 << 16)),),
                    maxshape=(None,), **_SMALL)
            # HDF5 allocates a chunk's file space when it writes the chunk out of its cache; at close it
            # does that in an order that depends on the process's HDF5 ids, so the same content landed at
            # other offsets in a worker than in the main process: write every dataset out now, by name
            import h5py

            names: list[str] = []
            self._f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
            for name in sorted(names):
                self._f[name].flush()
            attrs = dict(self._attrs)
            # the machine is not part of a scene: a scene is the same whichever node of a cluster made it
            attrs.update(provenance(machine=False))
            json_keys = []
            for k, v in attrs.items():
                val, is_json = _encode_attr(k, v)
                self._f.attrs[k] = val
                if is_json:
                    json_keys.append(k)
            self._f.attrs["_json_attrs"] = json.dumps(sorted(json_keys))
            self._f.attrs["schema_version"] = SCHEMA_VERSION
            self._f.close()
            fd = os.open(self.partial_path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(self.partial_path, self.path)
        except BaseException:
            self.abort()
            raise
        self._done = True
        self._final = self.path
        self._buf = {}
        return self.path

    def abort(self) -> None:
        """Drop the scene: close and remove the partial file (an existing final file is left untouched)."""
        if self._done:
            return
        self._done = self._aborted = True
        self._buf = {}
        f = getattr(self, "_f", None)
        if f is not None:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - closing a broken file must not hide the original error
                pass
        try:
            self.partial_path.unlink()
        except FileNotFoundError:
            pass


# ---------------------------------------------------------------------------------------------------------
# reader
def _open_h5(path: Path) -> Any:
    """Open a PanoScan file read-only or raise a one-line FormatError."""
    import h5py

    if not path.exists():
        raise FormatError(f"{path}: no such file")
    if path.is_dir():
        raise FormatError(f"{path}: is a folder, not a scene file")
    try:
        return h5py.File(path, "r", rdcc_nbytes=_READ_CACHE, rdcc_nslots=1021)
    except OSError as exc:
        raise FormatError(f"{path}: not a readable HDF5 file (truncated or not HDF5: {_one_line(exc)})") from None


def _check_schema(path: Path, f: Any) -> None:
    if "schema_version" not in f.attrs:
        raise FormatError(f"{path}: not a PanoScan scene file (no schema_version attribute)")
    v = _plain(f.attrs["schema_version"])
    if v != SCHEMA_VERSION:
        raise FormatError(f"{path}: scene schema version {v!r}; this PanoScan reads version {SCHEMA_VERSION}")


class Scene:
    """Lazy read access to a scene file; nothing but metadata is read until asked for.

    Args:
        path: the scene file.

    Raises:
        FormatError: the file is missing, truncated, not HDF5, not a PanoScan scene, of another schema
            version, or lacks the event datasets or calibration size (one line naming the file).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._f = _open_h5(self.path)
        try:
            _check_schema(self.path, self._f)
            for name in ("events/x", "events/y", "events/t", "events/p", "events/ms_to_idx"):
                if name not in self._f:
                    raise FormatError(f"{self.path}: missing dataset /{name}")
            cal = self._f.get("calibration")
            if cal is None or "width" not in cal.attrs or "height" not in cal.attrs:
                raise FormatError(f"{self.path}: missing /calibration width/height attributes")
            self.width = int(cal.attrs["width"])
            self.height = int(cal.attrs["height"])
            self._ev = {k: self._f["events"][k] for k in EVENT_FIELDS}
            self.num_events = int(self._ev["t"].shape[0])
            self._attrs: dict[str, Any] | None = None
            self._ms: np.ndarray | None = None
            self._traj: tuple[np.ndarray, np.ndarray] | None = None
        except FormatError:
            self._f.close()
            raise
        except Exception as exc:
            self._f.close()
            raise FormatError(f"{self.path}: unreadable scene file ({_one_line(exc)})") from None

    # -- lifetime --------------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the file."""
        try:
            self._f.close()
        except Exception:  # noqa: BLE001 - closing twice or after a failure is harmless
            pass

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Scene({str(self.path)!r}, {self.width}x{self.height}, events={self.num_events})"

    def _read(self, what: str, fn: Any) -> Any:
        try:
            return fn()
        except FormatError:
            raise
        except (OSError, KeyError, ValueError, RuntimeError) as exc:
            raise FormatError(f"{self.path}: {what}: unreadable ({_one_line(exc)})") from None

    def _dataset(self, name: str) -> Any:
        if name not in self._f:
            raise FormatError(f"{self.path}: missing dataset /{name}")
        return self._f[name]

    # -- metadata --------------------------------------------------------------------------------------
    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes, JSON values decoded (a copy)."""
        if self._attrs is None:
            self._attrs = self._read("attributes", lambda: _decode_attrs(self._f.attrs))
        return json.loads(json.dumps(self._attrs, default=_json_default))

    @property
    def camera(self) -> Any:
        """The calibration as a :class:`panoscan.geometry.Camera`."""
        from panoscan.geometry import Camera

        cal = self._f["calibration"].attrs
        for k in ("K", "distortion", "dist_coeffs"):
            if k not in cal:
                raise FormatError(f"{self.path}: /calibration lacks the {k!r} attribute")
        d = {"width": self.width, "height": self.height, "K": np.asarray(cal["K"], dtype=np.float64).tolist(),
             "distortion": _plain(cal["distortion"]),
             "dist_coeffs": [float(c) for c in np.atleast_1d(np.asarray(cal["dist_coeffs"], dtype=np.float64))]}
        try:
            return Camera.from_dict(d)
        except PanoScanError as exc:
            raise FormatError(f"{self.path}: /calibration: {exc}") from None

    @property
    def t_range_us(self) -> tuple[int, int]:
        """(first, last) event time in microseconds; (0, 0) without events."""
        if self.num_events == 0:
            return (0, 0)
        t = self._ev["t"]
        return self._read("/events/t", lambda: (int(t[0]), int(t[-1])))

    @property
    def duration_us(self) -> int:
        """Last minus first event time."""
        t0, t1 = self.t_range_us
        return t1 - t0

    # -- events ----------------------------------------------------------------------------------------
    @property
    def ms_to_idx(self) -> np.ndarray:
        """The millisecond index (a copy)."""
        return self._ms_index().copy()

    def _ms_index(self) -> np.ndarray:
        if self._ms is None:
            self._ms = self._read("/events/ms_to_idx",
                                  lambda: np.asarray(self._f["events/ms_to_idx"][:], dtype=np.int64))
        return self._ms

    def index_at(self, t_us: int) -> int:
        """Index of the first event with ``t >= t_us`` (reads at most one millisecond of t)."""
        n = self.num_events
        if n == 0:
            return 0
        t_us = int(t_us)
        if t_us <= 0:
            return 0
        ms = self._ms_index()
        k_lo = t_us // 1000
        if k_lo >= ms.shape[0]:
            return n
        lo = int(ms[k_lo])
        k_hi = -(-t_us // 1000)
        hi = int(ms[k_hi]) if k_hi < ms.shape[0] else n
        if hi <= lo:
            return lo
        t = self._read("/events/t", lambda: self._ev["t"][lo:hi])
        return lo + int(np.searchsorted(t, t_us, side="left"))

    def _slice(self, i0: int, i1: int) -> np.ndarray:
        out = np.empty(max(0, i1 - i0), dtype=EVENT_DTYPE)
        if i1 > i0:
            for f in EVENT_FIELDS:
                out[f] = self._read(f"/events/{f}", lambda f=f: self._ev[f][i0:i1])
        return out

    def read_field(self, name: str, i0: int = 0, i1: int | None = None) -> np.ndarray:
        """One event field (``x``, ``y``, ``t`` or ``p``) for indices ``i0:i1``, without packing the others."""
        if name not in EVENT_FIELDS:
            from panoscan.errors import unknown_name

            raise unknown_name("event field", name, list(EVENT_FIELDS))
        return self._read(f"/events/{name}", lambda: self._ev[name][int(i0):None if i1 is None else int(i1)])

    def _bounds(self, t0_us: int | None, t1_us: int | None) -> tuple[int, int]:
        i0 = 0 if t0_us is None else self.index_at(t0_us)
        i1 = self.num_events if t1_us is None else self.index_at(t1_us)
        return i0, max(i0, i1)

    def events(self, t0_us: int | None = None, t1_us: int | None = None) -> np.ndarray:
        """Events with ``t0_us <= t < t1_us`` (None: open end) as an EVENT_DTYPE array."""
        return self._slice(*self._bounds(t0_us, t1_us))

    def iter_events(self, chunk: int = 1_000_000, t0_us: int | None = None,
                    t1_us: int | None = None) -> Iterator[np.ndarray]:
        """Yield the events (of ``[t0_us, t1_us)``) in order, ``chunk`` at a time."""
        if int(chunk) <= 0:
            raise PanoScanError(f"iter_events chunk must be positive, got {chunk}")
        i0, i1 = self._bounds(t0_us, t1_us)
        for i in range(i0, i1, int(chunk)):
            yield self._slice(i, min(i1, i + int(chunk)))

    # -- trajectory ------------------------------------------------------------------------------------
    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_us int64 [N], q float64 [N, 4]) camera-to-world (copies)."""
        if self._traj is None:
            t = self._read("/trajectory/t", lambda: np.asarray(self._dataset("trajectory/t")[:], dtype=np.int64))
            q = self._read("/trajectory/q", lambda: np.asarray(self._dataset("trajectory/q")[:], dtype=np.float64))
            if t.ndim != 1 or q.shape != (t.shape[0], 4) or t.shape[0] == 0:
                raise FormatError(f"{self.path}: /trajectory: t {t.shape} and q {q.shape} do not match [N], [N, 4]")
            self._traj = (t, q)
        return self._traj[0].copy(), self._traj[1].copy()

    def quats_at(self, t_us: np.ndarray) -> np.ndarray:
        """Camera-to-world quaternions at the given times (slerp, clamped at the ends)."""
        from panoscan.geometry import interpolate_quats

        t, q = self.trajectory
        return interpolate_quats(t, q, np.asarray(t_us))

    def rotations_at(self, t_us: np.ndarray) -> np.ndarray:
        """Camera-to-world rotation matrices [M, 3, 3] at the given times (slerp, clamped at the ends)."""
        from panoscan.geometry import quat_to_matrix

        return quat_to_matrix(self.quats_at(t_us))

    # -- ground truth and frames -----------------------------------------------------------------------
    @property
    def has_gt(self) -> bool:
        """Whether /gt/luma and /gt/mask are present."""
        return "gt/luma" in self._f and "gt/mask" in self._f

    @property
    def gt_luma(self) -> np.ndarray:
        """Ground-truth luma panorama, H x 2H float32 in [0, 1]."""
        return self._read("/gt/luma", lambda: np.asarray(self._dataset("gt/luma")[:], dtype=np.float32))

    @property
    def gt_mask(self) -> np.ndarray:
        """Coverage mask, H x 2H uint8 (1 = seen during the scan)."""
        return self._read("/gt/mask", lambda: np.asarray(self._dataset("gt/mask")[:], dtype=np.uint8))

    @property
    def gt_linear(self) -> np.ndarray | None:
        """Linear-luminance panorama (float32) or None when not stored."""
        if "gt/linear" not in self._f:
            return None
        return self._read("/gt/linear", lambda: np.asarray(self._f["gt/linear"][:], dtype=np.float32))

    @property
    def y_white(self) -> float:
        """The white level Y_white used to make the luma (1.0 when not recorded)."""
        g = self._f.get("gt")
        return float(g.attrs["y_white"]) if g is not None and "y_white" in g.attrs else 1.0

    @property
    def pano_shape(self) -> tuple[int, int] | None:
        """(H, W) of the ground truth, or None without ground truth."""
        if "gt/luma" not in self._f:
            return None
        h, w = self._f["gt/luma"].shape[:2]
        return int(h), int(w)

    @property
    def has_frames(self) -> bool:
        """Whether /frames and /frames_t are present."""
        return "frames" in self._f and "frames_t" in self._f

    @property
    def num_frames(self) -> int:
        """Number of stored frames (0 without frames)."""
        return int(self._f["frames"].shape[0]) if self.has_frames else 0

    def frames(self, i0: int = 0, i1: int | None = None) -> np.ndarray:
        """Stored frames ``i0:i1`` as float32 [T, height, width]."""
        ds = self._dataset("frames")
        return self._read("/frames", lambda: np.asarray(ds[int(i0):None if i1 is None else int(i1)],
                                                        dtype=np.float32))

    @property
    def frames_t(self) -> np.ndarray:
        """Times (us, int64) of the stored frames."""
        return self._read("/frames_t", lambda: np.asarray(self._dataset("frames_t")[:], dtype=np.int64))


# ---------------------------------------------------------------------------------------------------------
# validation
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


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while True:
                b = fh.read(1 << 20)
                if not b:
                    break
                h.update(b)
    except OSError as exc:
        raise PanoScanError(f"{path}: cannot read ({_one_line(exc)})") from None
    return h.hexdigest()
