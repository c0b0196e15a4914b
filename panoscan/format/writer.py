"""The streaming scene-file writer (docs/FORMAT.md).

It keeps at most one chunk of events in memory and builds ``ms_to_idx`` as the events stream in; the file
is written as ``<name>.partial`` and renamed when complete, so a half-written scene never looks complete.
"""


from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.format._common import (
    _EVENT_DTYPES,
    _GZIP1,
    _QUAT_TOL,
    _RESERVED,
    _SMALL,
    COMPRESSION_PRESETS,
    EVENT_FIELDS,
    SCHEMA_VERSION,
    _encode_attr,
    _MsIndexBuilder,
    _one_line,
)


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
