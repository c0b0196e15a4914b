"""Readers for real event recordings: events, calibration and angular velocity (pure functions).

Event files (the format is recognised by content, never by name alone):

- **text**, one event a line, ``t x y p`` (the Event Camera Dataset's ``events.txt``): t in seconds
  (a float such as ``13.582595999``) or integer microseconds, p in {0, 1} or {-1, +1}. Lines starting
  with ``#`` or ``%`` are comments; a first data line of two integers is the sensor size ``width height``
  (rpg_e2vid's text format).
- **HDF5** with 1-D datasets ``x``, ``y``, ``t``, ``p`` in the root, ``/events`` (DSEC, PanoScan) or
  ``/raw_events`` (event-vision-library), or a compound dataset ``/events`` or ``/CD/events`` with those
  fields (Prophesee's layout, when it is not compressed with a filter plugin). A root dataset or attribute
  ``t_offset`` (DSEC, microseconds) is added to t. ``width``/``height`` attributes give the sensor size.
- **.npy / .npz** structured arrays with fields x, y, t, p (e.g. a decoder's output).

AEDAT 2/3/4, Prophesee RAW (EVT 2/3) and DAT, N-MNIST/N-Caltech101 ``.bin`` and rosbags are recognised and
refused with an error that names the format and what to convert it to (no heavy decoder is a dependency).

Field aliases: ``ts``/``timestamp``/``timestamps`` for t, ``polarity``/``pol`` for p. Time units
(``t_unit``): ``"s"``, ``"us"`` or ``"auto"`` (text: a t written with a decimal point or an exponent is
seconds, else microseconds; arrays: integers are microseconds, floats are seconds unless every value of
the first block is a whole number, then microseconds stored as floats; float32 times whose resolution is
coarser than 1 us are refused). Events are
returned with t in integer microseconds from the first event (``t_offset_us`` keeps the original time
of t = 0), sorted by t (a stable sort when the file is not, counted in ``resorted``), p in {-1, +1}.

A recording is read into memory: ~13 bytes per event once converted (text is parsed in blocks of
``block_lines`` lines, so the float parse never holds more than one block).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name
from panoscan.events import EVENT_DTYPE

__all__ = ["T_UNITS", "UNSUPPORTED_FORMATS", "EventRecording", "AngularVelocity", "detect_format",
           "read_events", "read_text_events", "read_hdf5_events", "read_npy_events", "read_calibration",
           "read_angular_velocity", "integrate_angular_velocity", "parse_size"]

#: Accepted values of ``t_unit``.
T_UNITS: tuple[str, ...] = ("auto", "s", "us")
#: Formats recognised and refused (name -> what to do instead).
UNSUPPORTED_FORMATS: dict[str, str] = {
    "AEDAT 4 (iniVation DV)": "convert it with dv-processing (or the `aedat` Python package) to HDF5 x/y/t/p "
                              "datasets or a `t x y p` text file",
    "AEDAT 2/3 (jAER / cAER)": "convert it with jAER or the `dv` Python package to HDF5 or `t x y p` text",
    "Prophesee RAW (EVT 2.0 / 3.0)": "convert it with Metavision's metavision_file_to_hdf5 (then to a plain, "
                                     "plugin-free HDF5) or expelliarmus to .npy (fields t, x, y, p)",
    "Prophesee DAT": "convert it with Metavision (or the prophesee-automotive loaders) to .npy or HDF5",
    "N-MNIST / N-Caltech101 binary (.bin)": "decode it (e.g. with tonic) and save a .npy with fields t, x, y, p",
    "ROS bag": "extract the dvs/events topic (e.g. with rpg's bag_to_txt or dvs_msgs tools) to `t x y p` text",
}
_X = ("x",)
_Y = ("y",)
_T = ("t", "ts", "timestamp", "timestamps")
_P = ("p", "polarity", "pol")
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_SPAN_S = 86_400.0  # a recording longer than a day is a unit mistake


@dataclass(frozen=True)
class EventRecording:
    """A real event recording, converted to the PanoScan conventions.

    Attributes:
        events: EVENT_DTYPE array, t in us from the first event (t[0] = 0), sorted by t, p in {-1, +1}.
        t_offset_us: the original timestamp, in microseconds, of t = 0.
        t_unit: the unit the file's t was read in (``"s"`` or ``"us"``).
        format: ``"text"``, ``"hdf5"`` or ``"npy"``.
        layout: where the events were found (e.g. ``"/raw_events/{x,y,t,p}"``, ``"t x y p text"``).
        polarity_encoding: ``"0/1"`` (0 became -1) or ``"-1/+1"``.
        size: the sensor (width, height) the file states, or None.
        resorted: events that were out of time order in the file (stable-sorted here).
    """

    events: np.ndarray
    t_offset_us: int
    t_unit: str
    format: str
    layout: str
    polarity_encoding: str
    size: tuple[int, int] | None = None
    resorted: int = 0

    @property
    def num_events(self) -> int:
        """Number of events."""
        return int(self.events.shape[0])

    @property
    def duration_us(self) -> int:
        """Last event time (the first is 0)."""
        return int(self.events["t"][-1]) if self.num_events else 0


@dataclass(frozen=True)
class AngularVelocity:
    """Camera angular velocity in rad/s, camera frame (OpenCV axes), from an IMU.

    Attributes:
        omega: [N, 3] rad/s; one row for a constant rate over the whole recording.
        t_us: [N] sample times in the events' time base (us from the first event), or None when constant.
        kind: ``"constant"`` or ``"gyro_log"``.
    """

    omega: np.ndarray
    t_us: np.ndarray | None = None
    kind: str = "constant"
    meta: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------- helpers
def _check_t_unit(t_unit: str) -> None:
    if t_unit not in T_UNITS:
        raise unknown_name("time unit (--t-unit)", t_unit, list(T_UNITS))


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (width, height).

    Raises:
        PanoScanError: not two positive integers that fit uint16 coordinates.
    """
    parts = str(text).lower().replace("*", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise PanoScanError(f"--size must be WIDTHxHEIGHT (e.g. 240x180), got {text!r}") from None
    if not (0 < w <= 65535 and 0 < h <= 65535):
        raise PanoScanError(f"--size must be two integers in 1..65535, got {text!r}")
    return w, h


def detect_format(path: str | os.PathLike[str]) -> str:
    """``"text"``, ``"hdf5"`` or ``"npy"`` for a file this module reads.

    Raises:
        PanoScanError: no such file, a folder, or a recognised but unsupported format (named, with what to
            convert it to), or an unrecognised binary file.
    """
    p = Path(path)
    if not p.exists():
        raise PanoScanError(f"{p}: no such file")
    if p.is_dir():
        raise PanoScanError(f"{p}: is a folder, expected an event file")
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if head.startswith(_HDF5_MAGIC):
        return "hdf5"
    if head.startswith(_NPY_MAGIC) or (head.startswith(_ZIP_MAGIC) and p.suffix.lower() == ".npz"):
        return "npy"
    unsupported = _unsupported(p, head)
    if unsupported is not None:
        raise PanoScanError(f"{p}: {unsupported} files are not supported; "
                            f"{UNSUPPORTED_FORMATS[unsupported]}, then import that")
    if not _is_text(head):
        raise PanoScanError(f"{p}: an unrecognised binary file (supported: `t x y p` text, HDF5 with x/y/t/p, "
                            f".npy/.npz with fields x, y, t, p; recognised but unsupported: "
                            f"{', '.join(UNSUPPORTED_FORMATS)})")
    return "text"


def _unsupported(p: Path, head: bytes) -> str | None:
    suffix = p.suffix.lower()
    if head.startswith(b"#!AER-DAT4") or suffix == ".aedat4":
        return "AEDAT 4 (iniVation DV)"
    if head.startswith(b"#!AER-DAT") or suffix == ".aedat":
        return "AEDAT 2/3 (jAER / cAER)"
    if head.startswith(b"#ROSBAG") or suffix == ".bag":
        return "ROS bag"
    if head.startswith(b"%"):
        text = head.decode("latin-1").lower()
        if "evt" in text or suffix == ".raw":
            return "Prophesee RAW (EVT 2.0 / 3.0)"
        if "data file containing" in text or suffix == ".dat":
            return "Prophesee DAT"
    if suffix == ".raw":
        return "Prophesee RAW (EVT 2.0 / 3.0)"
    if suffix == ".dat" and b"\0" in head:
        return "Prophesee DAT"
    if suffix == ".bin" and not _is_text(head):
        return "N-MNIST / N-Caltech101 binary (.bin)"
    return None


def _is_text(head: bytes) -> bool:
    """Whether the first bytes of a file look like UTF-8 text (a character cut at the end is fine)."""
    import codecs

    try:
        codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError:
        return False
    return b"\0" not in head


def _polarity(p: np.ndarray, where: str, seen: set[int]) -> np.ndarray:
    """Map a polarity block to {-1, +1}; ``seen`` collects the raw values over the whole file."""
    raw = np.asarray(p)
    if raw.dtype == np.bool_:
        raw = raw.astype(np.int8)
    if raw.dtype.kind == "f":
        if not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)):
            raise PanoScanError(f"{where}: polarity must be 0/1 or -1/+1, got non-integer values")
    vals = np.unique(raw)
    seen.update(int(v) for v in vals[:4])
    bad = sorted(v for v in seen if v not in (-1, 0, 1))
    if bad or {-1, 0} <= seen:
        raise PanoScanError(f"{where}: polarity must be 0/1 or -1/+1 throughout, got values "
                            f"{sorted(seen)[:6]}")
    return np.where(raw > 0, 1, -1).astype(np.int8)


def _coords(a: np.ndarray, name: str, where: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise PanoScanError(f"{where}: {name} must be integer pixel coordinates")
    if a.size and (a.min() < 0 or a.max() > 65535):
        bad = a.min() if a.min() < 0 else a.max()
        raise PanoScanError(f"{where}: {name} = {bad} is not a pixel coordinate (0..65535)")
    return a.astype(np.uint16)


def _times_us(t: np.ndarray, unit: str, where: str) -> np.ndarray:
    """Block of raw times -> int64 us in the file's time base."""
    t = np.asarray(t)
    if t.dtype.kind == "f" and not np.all(np.isfinite(t)):
        raise PanoScanError(f"{where}: t has non-finite values")
    if t.dtype == np.float32 and t.size:
        res_us = float(np.spacing(np.abs(t).max())) * (1e6 if unit == "s" else 1.0)
        if res_us > 1.0:
            raise PanoScanError(f"{where}: t is float32, which resolves only {res_us:.3g} us at t = "
                                f"{float(np.abs(t).max()):.9g} {unit}: store t as float64 or integer microseconds")
    if unit == "s":
        return np.rint(t.astype(np.float64) * 1e6).astype(np.int64)
    if t.dtype.kind == "f" and np.any(t != np.round(t)):
        raise PanoScanError(f"{where}: t has fractions of a microsecond; if t is in seconds pass --t-unit s")
    return t.astype(np.int64)


def _finish(parts: dict[str, list[np.ndarray]], *, t_unit: str, fmt: str, layout: str, seen_p: set[int],
            size: tuple[int, int] | None, where: str, t_offset_us: int = 0) -> EventRecording:
    """Concatenate blocks, shift t to start at 0, sort if needed, check the span."""
    n = sum(a.shape[0] for a in parts["t"])
    if n == 0:
        raise PanoScanError(f"{where}: no events")
    ev = np.empty(n, dtype=EVENT_DTYPE)
    for k in ("x", "y", "t", "p"):
        ev[k] = np.concatenate(parts[k]) if parts[k] else np.zeros(0)
    t = ev["t"]
    resorted = 0
    if n > 1:
        dec = np.diff(t) < 0
        if dec.any():
            resorted = int(np.count_nonzero(dec))
            ev = ev[np.argsort(t, kind="stable")]
    t0 = int(ev["t"][0])
    ev["t"] -= t0
    span_s = int(ev["t"][-1]) * 1e-6
    if span_s > _MAX_SPAN_S:
        hint = "; if t is in microseconds pass --t-unit us" if t_unit == "s" else ""
        raise PanoScanError(f"{where}: the events span {span_s:.4g} s (> one day): a time-unit mistake?{hint}")
    enc = "-1/+1" if -1 in seen_p else "0/1"
    return EventRecording(events=ev, t_offset_us=t0 + int(t_offset_us), t_unit=t_unit, format=fmt,
                          layout=layout, polarity_encoding=enc, size=size, resorted=resorted)


# ---------------------------------------------------------------------------------------------------- text
def _data_lines(fh: Any) -> Any:
    """(line number, text) of the non-empty, non-comment lines."""
    for no, line in enumerate(fh, 1):
        s = line.strip()
        if s and not s.startswith(("#", "%")):
            yield no, s


def read_text_events(path: str | os.PathLike[str], *, t_unit: str = "auto",
                     block_lines: int = 1 << 20) -> EventRecording:
    """Read a ``t x y p`` text file (see the module docstring).

    Args:
        path: the file.
        t_unit: ``"s"``, ``"us"`` or ``"auto"``.
        block_lines: lines parsed at a time.

    Raises:
        PanoScanError: unreadable file, a line that is not four numbers, bad coordinates or polarity, no
            events, or an unknown ``t_unit``.
    """
    _check_t_unit(t_unit)
    p = Path(path)
    if block_lines < 1:
        raise PanoScanError(f"block_lines must be >= 1, got {block_lines}")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "y", "t", "p")}
    seen: set[int] = set()
    size = None
    unit = t_unit
    try:
        fh = open(p, encoding="utf-8", errors="strict")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise PanoScanError(f"{p}: cannot read ({' '.join(str(exc).split())})") from None
    try:
        lines = _data_lines(fh)
        first = True
        while True:
            block = list(itertools.islice(lines, block_lines))
            if not block:
                break
            if first:
                first = False
                toks = block[0][1].split()
                if len(toks) == 2 and all(tok.isdigit() for tok in toks):
                    size = (int(toks[0]), int(toks[1]))
                    block = block[1:]
                    if not block:
                        continue
                if unit == "auto":
                    t_tok = block[0][1].split()[0]
                    unit = "s" if any(c in t_tok for c in ".eE") else "us"
            no0 = block[0][0]
            try:
                arr = np.loadtxt([s for _, s in block], dtype=np.float64, ndmin=2)
            except ValueError as exc:
                raise PanoScanError(f"{p}: lines {no0}..{block[-1][0]}: not `t x y p` numbers "
                                    f"({' '.join(str(exc).split())})") from None
            if arr.shape[1] != 4:
                raise PanoScanError(f"{p}: line {no0}: {arr.shape[1]} columns, expected 4 (t x y p)")
            where = f"{p}: lines {no0}..{block[-1][0]}"
            parts["t"].append(_times_us(arr[:, 0], unit, where))
            parts["x"].append(_coords(arr[:, 1], "x", where))
            parts["y"].append(_coords(arr[:, 2], "y", where))
            parts["p"].append(_polarity(arr[:, 3], where, seen))
    except UnicodeDecodeError:
        raise PanoScanError(f"{p}: not a text file (a line is not UTF-8)") from None
    finally:
        fh.close()
    return _finish(parts, t_unit=unit if unit != "auto" else "us", fmt="text", layout="t x y p text",
                   seen_p=seen, size=size, where=str(p))


# ---------------------------------------------------------------------------------------------------- arrays
def _pick(names: Any, options: tuple[str, ...]) -> str | None:
    for o in options:
        if o in names:
            return o
    return None


def _array_unit(t_unit: str, t: np.ndarray) -> str:
    """The unit of an array's times: as given, else integers and whole-number floats us, other floats s."""
    if t_unit != "auto":
        return t_unit
    if t.dtype.kind != "f":
        return "us"
    return "us" if bool(np.all(t == np.round(t))) else "s"


def _read_fields(get: Any, n: int, names: dict[str, str], t_unit: str, where: str, block: int
                 ) -> tuple[dict[str, list[np.ndarray]], set[int], str]:
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "y", "t", "p")}
    seen: set[int] = set()
    unit = None
    for i in range(0, n, block):
        j = min(n, i + block)
        t = np.asarray(get(names["t"], i, j))
        if t.dtype.kind not in "fiu":
            raise PanoScanError(f"{where}: t has dtype {t.dtype}, expected numbers")
        if unit is None:  # decided once, on the first block (a later block must agree: see _times_us)
            unit = _array_unit(t_unit, t)
        w = f"{where}: events {i}..{j - 1}"
        parts["t"].append(_times_us(t, unit, w))
        parts["x"].append(_coords(get(names["x"], i, j), "x", w))
        parts["y"].append(_coords(get(names["y"], i, j), "y", w))
        parts["p"].append(_polarity(get(names["p"], i, j), w, seen))
    return parts, seen, unit or "us"


def read_hdf5_events(path: str | os.PathLike[str], *, t_unit: str = "auto",
                     block: int = 1 << 22) -> EventRecording:
    """Read events from an HDF5 file (layouts in the module docstring).

    Raises:
        PanoScanError: not readable, no supported layout (the message lists what the file holds), fields of
            different lengths, data compressed with an unavailable filter plugin, bad values.
    """
    import h5py

    _check_t_unit(t_unit)
    p = Path(path)
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise PanoScanError(f"{p}: not a readable HDF5 file ({' '.join(str(exc).split())})") from None
    try:
        size = _hdf5_size(f)
        offset = _hdf5_t_offset(f)
        for gname in ("events", "raw_events", "CD/events", ""):
            if gname and gname not in f:
                continue
            g = f[gname] if gname else f
            if isinstance(g, h5py.Group):
                keys = set(g.keys())
                names = {"x": _pick(keys, _X), "y": _pick(keys, _Y), "t": _pick(keys, _T), "p": _pick(keys, _P)}
                if all(names.values()) and all(isinstance(g[v], h5py.Dataset) for v in names.values()):
                    ds = {k: g[v] for k, v in names.items()}
                    lens = {k: int(d.shape[0]) if d.ndim == 1 else -1 for k, d in ds.items()}
                    if -1 in lens.values() or len(set(lens.values())) != 1:
                        raise PanoScanError(f"{p}: /{gname}: x, y, t, p must be 1-D of one length, got "
                                            f"{ {k: d.shape for k, d in ds.items()} }")
                    layout = f"/{gname}/{{{','.join(names[k] for k in ('x', 'y', 't', 'p'))}}}" if gname else (
                        f"/{{{','.join(names[k] for k in ('x', 'y', 't', 'p'))}}}")
                    size = size or _hdf5_size(g)
                    return _hdf5_read(p, lambda name, i, j, g=g: g[name][i:j], lens["t"], names, t_unit,
                                      layout, size, offset, block)
            elif isinstance(g, h5py.Dataset) and g.dtype.names:
                fields = set(g.dtype.names)
                names = {"x": _pick(fields, _X), "y": _pick(fields, _Y), "t": _pick(fields, _T),
                         "p": _pick(fields, _P)}
                if all(names.values()) and g.ndim == 1:
                    return _hdf5_read(p, lambda name, i, j, g=g: g.fields(name)[i:j], int(g.shape[0]), names,
                                      t_unit, f"/{gname} (compound {', '.join(g.dtype.names)})", size, offset,
                                      block)
        held = []
        f.visititems(lambda name, obj: held.append(f"/{name} {obj.dtype} {obj.shape}")
                     if isinstance(obj, h5py.Dataset) else None)
        raise PanoScanError(f"{p}: no event layout found (supported: 1-D datasets x, y, t, p in /, /events or "
                            f"/raw_events, or a compound /events or /CD/events with those fields); the file holds "
                            f"{'; '.join(held[:8]) or 'no datasets'}{' ...' if len(held) > 8 else ''}")
    finally:
        f.close()


def _hdf5_read(p: Path, get: Any, n: int, names: dict[str, str], t_unit: str, layout: str,
               size: tuple[int, int] | None, offset: int, block: int) -> EventRecording:
    try:
        parts, seen, unit = _read_fields(get, n, names, t_unit, str(p), block)
    except OSError as exc:
        msg = " ".join(str(exc).split())
        if "filter" in msg.lower() or "plugin" in msg.lower():
            raise PanoScanError(f"{p}: {layout} is compressed with an HDF5 filter plugin that is not available "
                                f"({msg}); rewrite it without the plugin (e.g. h5repack -f NONE, or Metavision's "
                                "ECF decoder) and import that") from None
        raise PanoScanError(f"{p}: {layout}: unreadable ({msg})") from None
    return _finish(parts, t_unit=unit, fmt="hdf5", layout=layout, seen_p=seen, size=size, where=str(p),
                   t_offset_us=offset)


def _hdf5_size(obj: Any) -> tuple[int, int] | None:
    for a in (obj.attrs, obj["calibration"].attrs if "calibration" in obj else {}):
        for wk, hk in (("width", "height"), ("sensor_width", "sensor_height")):
            if wk in a and hk in a:
                try:
                    return int(a[wk]), int(a[hk])
                except (TypeError, ValueError):
                    return None
    return None


def _hdf5_t_offset(f: Any) -> int:
    if "t_offset" in f.attrs:
        return int(np.asarray(f.attrs["t_offset"]).reshape(-1)[0])
    if "t_offset" in f and getattr(f["t_offset"], "shape", None) is not None:
        return int(np.asarray(f["t_offset"][()]).reshape(-1)[0])
    return 0


def read_npy_events(path: str | os.PathLike[str], *, t_unit: str = "auto") -> EventRecording:
    """Read a ``.npy`` (or one-array / ``events`` ``.npz``) structured array with fields x, y, t, p.

    Raises:
        PanoScanError: not loadable, not a 1-D structured array with those fields, or bad values.
    """
    _check_t_unit(t_unit)
    p = Path(path)
    try:
        if p.suffix.lower() == ".npz":
            with np.load(p, allow_pickle=False) as z:
                keys = list(z.keys())
                key = "events" if "events" in keys else (keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise PanoScanError(f"{p}: holds {len(keys)} arrays ({', '.join(keys)}); name the events "
                                        "'events'")
                arr = z[key]
        else:
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise PanoScanError(f"{p}: not a readable .npy/.npz file ({' '.join(str(exc).split())})") from None
    fields = set(arr.dtype.names or ())
    names = {"x": _pick(fields, _X), "y": _pick(fields, _Y), "t": _pick(fields, _T), "p": _pick(fields, _P)}
    if arr.ndim != 1 or not all(names.values()):
        raise PanoScanError(f"{p}: expected a 1-D structured array with fields x, y, t, p, got dtype {arr.dtype} "
                            f"shape {arr.shape}")
    parts, seen, unit = _read_fields(lambda name, i, j: arr[name][i:j], int(arr.shape[0]), names, t_unit,
                                     str(p), 1 << 22)
    return _finish(parts, t_unit=unit, fmt="npy", layout=f"structured ({', '.join(arr.dtype.names)})",
                   seen_p=seen, size=None, where=str(p))


def read_events(path: str | os.PathLike[str], *, t_unit: str = "auto") -> EventRecording:
    """Read any supported event file (format recognised by :func:`detect_format`).

    Raises:
        PanoScanError: see :func:`detect_format` and the per-format readers.
    """
    _check_t_unit(t_unit)
    kind = detect_format(path)
    if kind == "hdf5":
        return read_hdf5_events(path, t_unit=t_unit)
    if kind == "npy":
        return read_npy_events(path, t_unit=t_unit)
    return read_text_events(path, t_unit=t_unit)


# ----------------------------------------------------------------------------------------------- calibration
def _numbers(path: Path, what: str) -> list[list[float]]:
    """Rows of numbers of a small text file (comments ``#`` and blank lines skipped)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PanoScanError(f"{path}: cannot read the {what} ({' '.join(str(exc).split())})") from None
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").strip()
        if not s:
            continue
        try:
            rows.append([float(tok) for tok in s.split()])
        except ValueError:
            raise PanoScanError(f"{path}: line {no}: not numbers: {line.strip()[:60]!r}") from None
    return rows


def read_calibration(path: str | os.PathLike[str], width: int, height: int) -> Any:
    """A :class:`panoscan.geometry.Camera` from a calibration file.

    Text: ``fx fy cx cy`` (pinhole), ``fx fy cx cy k1 k2 p1 p2`` or ``fx fy cx cy k1 k2 p1 p2 k3`` (radtan,
    OpenCV order; the Event Camera Dataset's ``calib.txt``), on one or more lines. JSON: a
    ``Camera.to_dict()`` (width/height, when given, must match the sensor).

    Raises:
        PanoScanError: unreadable, another count of numbers, or not a valid camera (e.g. fx <= 0).
    """
    from panoscan.geometry import Camera

    p = Path(path)
    if not p.is_file():
        raise PanoScanError(f"{p}: no such calibration file")
    if p.suffix.lower() == ".json":
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise PanoScanError(f"{p}: not readable JSON ({' '.join(str(exc).split())})") from None
        if not isinstance(d, dict):
            raise PanoScanError(f"{p}: expected a JSON object (Camera.to_dict), got {type(d).__name__}")
        got = (d.get("width", width), d.get("height", height))
        try:
            size = tuple(int(v) for v in got)
        except (TypeError, ValueError):
            raise PanoScanError(f"{p}: width and height must be integers, got {got[0]!r} x {got[1]!r}") from None
        if size != (int(width), int(height)):
            raise PanoScanError(f"{p}: calibration is for {got[0]} x {got[1]}, the sensor is {width} x {height}")
        try:
            return Camera.from_dict({**d, "width": int(width), "height": int(height)})
        except (PanoScanError, TypeError, ValueError, KeyError) as exc:
            raise PanoScanError(f"{p}: not a valid camera ({type(exc).__name__}: {exc}); expected the fields "
                                "of Camera.to_dict() (K, distortion, coeffs)") from None
    vals = [v for row in _numbers(p, "calibration") for v in row]
    if len(vals) not in (4, 8, 9):
        raise PanoScanError(f"{p}: {len(vals)} numbers; expected fx fy cx cy [k1 k2 p1 p2 [k3]] (4, 8 or 9)")
    fx, fy, cx, cy = vals[:4]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    coeffs = tuple(vals[4:])
    model = "radtan" if coeffs else "none"
    try:
        return Camera(int(width), int(height), K, model, coeffs)
    except PanoScanError as exc:
        raise PanoScanError(f"{p}: {exc}") from None


# ------------------------------------------------------------------------------------------ angular velocity
def read_angular_velocity(path: str | os.PathLike[str], *, t_unit: str = "auto",
                          t_offset_us: int = 0) -> AngularVelocity:
    """The camera's angular velocity (rad/s, camera frame) from a text file.

    One row ``wx wy wz``: a constant rate for the whole recording (the Event Camera Dataset's
    ``motion.txt``). Rows ``t wx wy wz``: a gyro log, t in the events' original time base and unit
    (``t_unit``; ``"auto"``: integers are microseconds, else seconds), shifted by ``t_offset_us`` (the
    recording's :attr:`EventRecording.t_offset_us`) into the events' time base.

    Raises:
        PanoScanError: unreadable, rows of another width, non-finite values, or log times not increasing.
    """
    _check_t_unit(t_unit)
    p = Path(path)
    if not p.is_file():
        raise PanoScanError(f"{p}: no such angular-velocity file")
    rows = _numbers(p, "angular velocity")
    widths = {len(r) for r in rows}
    if not rows or len(widths) != 1 or widths.pop() not in (3, 4) or (len(rows[0]) == 3 and len(rows) != 1):
        raise PanoScanError(f"{p}: expected one line `wx wy wz` (rad/s, camera frame) or lines `t wx wy wz` "
                            f"(a gyro log), got {len(rows)} line(s) of {sorted({len(r) for r in rows})} numbers")
    a = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise PanoScanError(f"{p}: non-finite values")
    if a.shape[1] == 3:
        return AngularVelocity(omega=a, kind="constant")
    unit = t_unit
    if unit == "auto":
        unit = "us" if np.all(a[:, 0] == np.round(a[:, 0])) else "s"
    t = _times_us(a[:, 0], unit, str(p)) - int(t_offset_us)
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise PanoScanError(f"{p}: gyro log times must be strictly increasing")
    return AngularVelocity(omega=a[:, 1:], t_us=t, kind="gyro_log", meta={"t_unit": unit})


def integrate_angular_velocity(av: AngularVelocity, t_end_us: int, *, rate_hz: float = 1000.0
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-only camera-to-world trajectory from an angular velocity, R(0) = identity.

    Body-frame integration ``R(t + dt) = R(t) exp(omega dt)``: for a constant rate ``R(t) = exp(omega t)``
    (closed form); a gyro log is held piecewise constant between its samples (the first sample before it,
    the last after it), every sample taking part whatever the log's rate. Sampled at ``rate_hz`` from 0
    to at least ``t_end_us``.

    Returns:
        (t_us int64 [N], q float64 [N, 4] w x y z).

    Raises:
        PanoScanError: ``rate_hz`` below 1 kHz (docs/FORMAT.md) or ``t_end_us`` negative.
    """
    from panoscan.geometry import quat_multiply, quat_normalize, rotvec_to_quat

    if not (math.isfinite(rate_hz) and rate_hz >= 1000.0):
        raise PanoScanError(f"trajectory rate must be >= 1000 Hz, got {rate_hz}")
    if t_end_us < 0:
        raise PanoScanError(f"t_end_us must be >= 0, got {t_end_us}")
    step = max(1, int(1e6 // rate_hz))
    n = -(-int(t_end_us) // step) + 1
    t = np.arange(n, dtype=np.int64) * step
    if av.kind == "constant" or av.t_us is None:
        w = np.asarray(av.omega, dtype=np.float64).reshape(-1, 3)[0]
        return t, quat_normalize(rotvec_to_quat(w[None, :] * (t[:, None] * 1e-6)))
    ts, om = np.asarray(av.t_us, dtype=np.int64), np.asarray(av.omega, dtype=np.float64)
    # every gyro sample is a breakpoint (a log faster than rate_hz is integrated, not undersampled): on
    # each interval between breakpoints omega is the latest sample at or before its start
    bp = np.union1d(t, ts[(ts > 0) & (ts < t[-1])])
    idx = np.clip(np.searchsorted(ts, bp[:-1], side="right") - 1, 0, len(ts) - 1)
    q = np.empty((len(bp), 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    q[1:] = rotvec_to_quat(om[idx] * (np.diff(bp) * 1e-6)[:, None])
    s = 1  # inclusive prefix product q[k] = inc[0] ... inc[k-1]: log2(N) vectorised steps (associative)
    while s < len(q):
        q[s:] = quat_multiply(q[:-s], q[s:])
        s *= 2
    return t, quat_normalize(q[np.searchsorted(bp, t)])
