"""Streaming event-file decoders: AEDAT4, Prophesee EVT 2/3, event_utils, v2e (N, 4), N-Caltech ``.bin``.

Also the plain formats of :mod:`panoscan.pipeline.readers` (text, HDF5 x/y/t/p, structured .npy).

A file is opened with :func:`open_event_file` (its format recognised by content, or named); the returned
:class:`EventFile` states what it found (format, layout, sensor size, time unit, polarity encoding) before
reading any event, and :meth:`EventFile.chunks` yields the events in bounded chunks (``EVENT_DTYPE``, t in
integer microseconds of the file's own time base, p in {-1, +1}). :func:`normalise_events` turns that raw
stream into the PanoScan convention (t from the first event, sorted, inside the sensor) chunk by chunk, so a
recording larger than memory imports with memory bounded by the chunk size and the reorder window.

Formats (``EVENT_FORMATS``):

- ``aedat4``: iniVation AEDAT 4.0 (DV), decoded by the MIT-licensed ``aedat`` package (Rust, packet by
  packet; ``pip install panoscan[formats]``); the first ``events`` stream; sensor size from its header.
- ``evt2`` / ``evt3``: Prophesee RAW (``%`` text header, then EVT 2.0 32-bit or EVT 3.0 16-bit words),
  decoded here (numba, :mod:`panoscan.pipeline._evt_kernels`). Sensor size from the header's
  ``geometry WxH`` / ``format ...;width=;height=`` or the sensor generation in ``plugin_name``.
- ``event_utils``: HDF5 ``/events/xs, ys, ts, ps`` (TimoStoff's event_utils / E2VID training data; ts in
  seconds when float); sensor size from the root attribute ``sensor_resolution`` (height, width).
- ``v2e-hdf5`` / ``v2e-npy``: an (N, 4) array, columns ``t x y p`` (v2e's ``--dvs_h5`` ``/events``: uint32,
  t in us, p 0/1; or a float .npy, t in seconds, p -1/+1).
- ``ncaltech``: N-MNIST / N-Caltech101 ``.bin`` (5 bytes an event; no sensor size in the file).
- ``hdf5``, ``npy``, ``text``: the layouts of :mod:`panoscan.pipeline.readers` (HDF5 and .npy chunked;
  text read whole, then chunked).

Errors are one line naming the file and the byte offset (raw formats) or event index (arrays).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name
from panoscan.events import EVENT_DTYPE

__all__ = ["EVENT_FORMATS", "ORDER_POLICIES", "EventFile", "StreamStats", "detect_event_format",
           "open_event_file", "normalise_events", "read_event_file"]

#: Formats :func:`open_event_file` reads (``"auto"`` recognises them by content).
EVENT_FORMATS: tuple[str, ...] = ("aedat4", "evt2", "evt3", "event_utils", "v2e-hdf5", "v2e-npy", "ncaltech",
                                  "hdf5", "npy", "text")
#: What :func:`normalise_events` does with events out of time order.
ORDER_POLICIES: tuple[str, ...] = ("sort", "refuse")
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_NPY_MAGIC = b"\x93NUMPY"
_AEDAT4_MAGIC = b"#!AER-DAT4.0"
# Prophesee sensor generations -> (width, height) when the header names no geometry
_PROPHESEE_SIZES = (("gen41", (1280, 720)), ("imx636", (1280, 720)), ("gen4", (1280, 720)),
                    ("imx646", (1280, 720)), ("gen31", (640, 480)), ("gen3", (640, 480)), ("imx8", (320, 320)),
                    ("genx320", (320, 320)))
_DEFAULT_CHUNK = 1 << 20


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@dataclass
class EventFile:
    """An opened event file: what it holds (known before any event is read) and its chunk iterator.

    Attributes:
        path: the file.
        format: one of :data:`EVENT_FORMATS`.
        layout: where/how the events are stored (e.g. ``"EVT 3.0 words after a 312-byte header"``).
        size: the sensor (width, height) the file states, or None.
        t_unit: the unit the file's times are in (``"us"`` or ``"s"``).
        polarity_encoding: ``"0/1"``, ``"-1/+1"`` or ``"bit"``.
        decoder: what decodes it (e.g. ``"aedat 2.3.0"``, ``"panoscan numba EVT 3.0"``).
        count: events in the file when known without decoding it (arrays), else None.
        header: the text header (RAW) or stream description (AEDAT4).
    """

    path: Path
    format: str
    layout: str
    size: tuple[int, int] | None
    t_unit: str
    polarity_encoding: str
    decoder: str
    count: int | None = None
    header: dict[str, Any] = field(default_factory=dict)
    _chunks: Callable[[int], Iterator[np.ndarray]] | None = field(default=None, repr=False)

    def chunks(self, chunk_events: int = _DEFAULT_CHUNK) -> Iterator[np.ndarray]:
        """Yield the file's events in chunks of at most ``chunk_events`` (file order, file time base, us).

        Raises:
            PanoScanError: corrupt or truncated data (naming the byte offset or event index).
        """
        if int(chunk_events) < 16:
            raise PanoScanError(f"chunk_events must be >= 16, got {chunk_events}")
        if self._chunks is None:
            raise PanoScanError(f"{self.path}: an EventFile made without a decoder; use open_event_file")
        return self._chunks(int(chunk_events))


# ------------------------------------------------------------------------------------------------ detection
def detect_event_format(path: str | os.PathLike[str]) -> str:
    """One of :data:`EVENT_FORMATS` for ``path``, recognised by content (the suffix only for ``.bin``).

    Raises:
        PanoScanError: no such file, a folder, or a file none of the formats matches (the message lists them).
    """
    p = Path(path)
    if not p.exists():
        raise PanoScanError(f"{p}: no such file")
    if p.is_dir():
        raise PanoScanError(f"{p}: is a folder, expected an event file")
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    if head.startswith(_HDF5_MAGIC):
        return _detect_hdf5(p)
    if head.startswith(_NPY_MAGIC):
        arr = _load_npy(p)
        return "v2e-npy" if arr.dtype.names is None else "npy"
    if head.startswith(_AEDAT4_MAGIC):
        return "aedat4"
    if head.startswith(b"#!AER-DAT"):
        raise PanoScanError(f"{p}: AEDAT 2/3 (jAER / cAER) is not supported; convert it with jAER or dv to AEDAT 4 "
                            "or HDF5")
    if head.startswith(b"%"):
        hdr = _raw_header_text(head)
        evt = _raw_encoding(hdr)
        if evt is not None:
            return evt
        if "data file containing" in hdr.lower():
            raise PanoScanError(f"{p}: Prophesee DAT is not supported; convert it with Metavision to RAW (EVT 3) "
                                "or HDF5")
        if p.suffix.lower() == ".raw":
            raise PanoScanError(f"{p}: a Prophesee RAW header without `evt 2.0` / `evt 3.0` or `format EVT2|EVT3`; "
                                "name the encoding with --format evt2 or evt3")
    if p.suffix.lower() == ".raw":
        raise PanoScanError(f"{p}: a .raw file without a Prophesee `%` header (wrong magic); name the encoding "
                            "with --format evt2 or evt3 if it is headerless EVT data")
    if p.suffix.lower() == ".bin" and b"\0" in head[:4096]:
        return "ncaltech"
    from panoscan.pipeline.readers import detect_format

    kind = detect_format(p)  # text, or its one-line refusal naming what the file looks like
    return kind


def _detect_hdf5(p: Path) -> str:
    import h5py

    try:
        with h5py.File(p, "r") as f:
            g = f.get("events")
            if isinstance(g, h5py.Group) and all(k in g for k in ("xs", "ys", "ts", "ps")):
                return "event_utils"
            for name in ("events", "event"):
                d = f.get(name)
                if isinstance(d, h5py.Dataset) and d.ndim == 2 and d.shape[1] == 4 and d.dtype.names is None:
                    return "v2e-hdf5"
    except OSError as exc:
        raise PanoScanError(f"{p}: not a readable HDF5 file ({_one_line(exc)})") from None
    return "hdf5"


def _raw_header_text(head: bytes) -> str:
    lines = []
    pos = 0
    while pos < len(head) and head[pos:pos + 1] == b"%":
        end = head.find(b"\n", pos)
        if end < 0:
            break
        lines.append(head[pos:end].decode("latin-1").rstrip("\r"))
        pos = end + 1
        if lines[-1].strip().lower() == "% end":
            break
    return "\n".join(lines)


def _raw_encoding(hdr: str) -> str | None:
    low = hdr.lower()
    if re.search(r"^% *evt +3\.0", low, re.M) or re.search(r"^% *format +evt3", low, re.M):
        return "evt3"
    if re.search(r"^% *evt +2\.0", low, re.M) or re.search(r"^% *format +evt2", low, re.M):
        return "evt2"
    return None


# --------------------------------------------------------------------------------------------------- open
def open_event_file(path: str | os.PathLike[str], *, format: str = "auto", t_unit: str = "auto") -> EventFile:
    """Open an event file for chunked reading.

    Args:
        path: the file.
        format: ``"auto"`` or one of :data:`EVENT_FORMATS`.
        t_unit: for array formats whose time unit is not fixed (``event_utils``, ``v2e-*``, ``hdf5``, ``npy``,
            ``text``): ``"auto"``, ``"s"`` or ``"us"``.

    Raises:
        PanoScanError: unknown format or time unit, unreadable file, wrong magic, a missing optional decoder.
    """
    from panoscan.pipeline.readers import _check_t_unit

    _check_t_unit(t_unit)
    if format != "auto" and format not in EVENT_FORMATS:
        raise unknown_name("event format (--format)", format, ["auto", *EVENT_FORMATS])
    p = Path(path)
    fmt = detect_event_format(p) if format == "auto" else format
    if not p.is_file():
        raise PanoScanError(f"{p}: no such file")
    opener = {"aedat4": _open_aedat4, "evt2": _open_raw, "evt3": _open_raw, "event_utils": _open_event_utils,
              "v2e-hdf5": _open_v2e_hdf5, "v2e-npy": _open_v2e_npy, "ncaltech": _open_ncaltech,
              "hdf5": _open_plain, "npy": _open_plain, "text": _open_plain}[fmt]
    return opener(p, fmt, t_unit)


# ----------------------------------------------------------------------------------------------- AEDAT 4
def _open_aedat4(p: Path, fmt: str, t_unit: str) -> EventFile:
    try:
        import aedat
    except ImportError:
        raise PanoScanError(f"{p}: AEDAT 4 needs the `aedat` package: pip install 'panoscan[formats]' "
                            "(or pip install aedat)") from None
    total = p.stat().st_size
    with open(p, "rb") as fh:  # magic, then a little-endian int32 header size and the header itself
        magic = fh.read(len(_AEDAT4_MAGIC) + 2)
        if not magic.startswith(_AEDAT4_MAGIC):
            raise PanoScanError(f"{p}: byte 0: not AEDAT 4.0 (the file must start with {_AEDAT4_MAGIC.decode()!r})")
        raw = fh.read(4)
    hdr_len = int.from_bytes(raw, "little") if len(raw) == 4 else -1
    if hdr_len <= 0 or len(magic) + 4 + hdr_len > total:
        raise PanoScanError(f"{p}: byte {len(magic)}: truncated AEDAT 4 header (header size "
                            f"{hdr_len if hdr_len >= 0 else 'missing'}, file {total} bytes)")
    try:
        streams = aedat.Decoder(str(p)).id_to_stream()
    except BaseException as exc:  # noqa: BLE001 - the Rust decoder raises plain exceptions or pyo3 panics
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        raise PanoScanError(f"{p}: not a readable AEDAT 4 file ({_one_line(exc)})") from None
    ev_ids = sorted(i for i, s in streams.items() if s.get("type") == "events")
    if not ev_ids:
        raise PanoScanError(f"{p}: no events stream (streams: "
                            f"{', '.join(str(s.get('type')) for s in streams.values())})")
    sid = ev_ids[0]
    s = streams[sid]
    size = (int(s["width"]), int(s["height"])) if "width" in s and "height" in s else None
    version = _dist_version("aedat")

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        buf: list[np.ndarray] = []
        have = 0
        done = 0
        try:
            dec = aedat.Decoder(str(p))
            for pk in dec:
                if pk.get("stream_id") != sid or "events" not in pk:
                    continue
                e = pk["events"]
                out = np.empty(len(e), dtype=EVENT_DTYPE)
                out["x"], out["y"] = e["x"], e["y"]
                out["t"] = e["t"].astype(np.int64)
                out["p"] = np.where(e["on"], 1, -1)
                buf.append(out)
                have += len(out)
                while have >= chunk_events:
                    cat = np.concatenate(buf)
                    yield cat[:chunk_events]
                    done += chunk_events
                    buf, have = [cat[chunk_events:]], have - chunk_events
        except (PanoScanError, KeyboardInterrupt, SystemExit, GeneratorExit):
            raise
        except BaseException as exc:  # noqa: BLE001 - plain exceptions or pyo3 panics from the Rust decoder
            raise PanoScanError(f"{p}: AEDAT 4 decoding failed after event {done + have} "
                                f"({_one_line(exc)}): truncated or corrupt") from None
        if have:
            yield np.concatenate(buf)

    return EventFile(p, fmt, f"AEDAT 4.0 stream {sid} (events)", size, "us", "bit", f"aedat {version}",
                     header={"streams": {str(k): v for k, v in streams.items()}}, _chunks=chunks)


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:  # pragma: no cover
        return "unknown"


# ---------------------------------------------------------------------------------------------- Prophesee
def _open_raw(p: Path, fmt: str, t_unit: str) -> EventFile:
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    hdr = _raw_header_text(head)
    n_hdr = 0
    pos = 0
    while pos < len(head) and head[pos:pos + 1] == b"%":
        end = head.find(b"\n", pos)
        if end < 0:
            raise PanoScanError(f"{p}: byte {pos}: the `%` header does not end (truncated file?)")
        line = head[pos:end].strip().lower()
        pos = end + 1
        if line == b"% end":
            break
    n_hdr = pos
    stated = _raw_encoding(hdr)
    if stated is not None and stated != fmt:
        raise PanoScanError(f"{p}: the header says {stated.upper()}, but --format {fmt} was given")
    size = _raw_size(hdr)
    word = 4 if fmt == "evt2" else 2
    total = p.stat().st_size
    body = total - n_hdr
    if body % word:
        raise PanoScanError(f"{p}: byte {total - body % word}: truncated ({body} bytes of {fmt.upper()} data after "
                            f"the {n_hdr}-byte header is not a whole number of {word}-byte words)")
    from panoscan.pipeline import _evt_kernels as K

    kernel = K.decode_evt2 if fmt == "evt2" else K.decode_evt3
    wdtype = np.dtype("<u4") if fmt == "evt2" else np.dtype("<u2")
    info: dict[str, Any] = {"text": hdr, "header_bytes": n_hdr}

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        state = np.zeros(K.STATE_LEN, dtype=np.int64)
        words_per_read = max(1024, chunk_events // 2)
        out = {k: np.empty(chunk_events + 12, dtype=dt) for k, dt in
               (("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8))}
        nw = body // word
        i = 0
        fh = open(p, "rb")  # noqa: SIM115 - read block by block (no memory map: RSS stays one block)
        fh.seek(n_hdr)
        while i < nw:
            stop = min(nw, i + words_per_read)
            block = np.fromfile(fh, dtype=wdtype, count=stop - i)
            if block.shape[0] != stop - i:
                fh.close()
                raise PanoScanError(f"{p}: byte {n_hdr + (i + block.shape[0]) * word}: the file ended early "
                                    "(it shrank while being read?)")
            j = 0
            while j < block.shape[0]:
                n, j_next, bad = kernel(block, j, out["x"], out["y"], out["t"], out["p"], state)
                if bad >= 0:
                    w = int(block[bad])
                    typ = w >> (28 if fmt == "evt2" else 12)
                    raise PanoScanError(f"{p}: byte {n_hdr + (i + bad) * word}: word 0x{w:0{2 * word}x} has event "
                                        f"type 0x{typ:x}, which {fmt.upper()} does not define (corrupt data, or "
                                        f"not {fmt.upper()})")
                j = j_next
                if n:
                    ev = np.empty(n, dtype=EVENT_DTYPE)
                    for k in ("x", "y", "t", "p"):
                        ev[k] = out[k][:n]
                    yield ev
            i = stop
        fh.close()
        skipped = int(state[K.EVT2_SKIPPED] if fmt == "evt2" else state[K.EVT3_SKIPPED])
        info["skipped_before_time_base"] = skipped

    kind = "EVT 2.0 32-bit" if fmt == "evt2" else "EVT 3.0 16-bit"
    return EventFile(p, fmt, f"{kind} words after a {n_hdr}-byte `%` header", size, "us", "bit",
                     f"panoscan numba {fmt.upper()}", header=info, _chunks=chunks)


def _raw_size(hdr: str) -> tuple[int, int] | None:
    low = hdr.lower()
    m = re.search(r"^% *geometry +(\d+) *x *(\d+)", low, re.M)
    if m:
        return int(m.group(1)), int(m.group(2))
    m_w = re.search(r"width *[=: ] *(\d+)", low)
    m_h = re.search(r"height *[=: ] *(\d+)", low)
    if m_w and m_h:
        return int(m_w.group(1)), int(m_h.group(1))
    m = re.search(r"^% *plugin_name +(\S+)", low, re.M)
    if m:
        for key, wh in _PROPHESEE_SIZES:
            if key in m.group(1):
                return wh
    return None


# ------------------------------------------------------------------------------------------ N-Caltech .bin
def _open_ncaltech(p: Path, fmt: str, t_unit: str) -> EventFile:
    total = p.stat().st_size
    if total % 5:
        raise PanoScanError(f"{p}: byte {total - total % 5}: truncated (N-Caltech/N-MNIST .bin holds 5-byte events; "
                            f"{total} bytes is not a multiple of 5)")
    from panoscan.pipeline import _evt_kernels as K

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        state = np.zeros(1, dtype=np.int64)
        out = {k: np.empty(chunk_events, dtype=dt) for k, dt in
               (("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8))}
        if total == 0:
            return
        step = 5 * chunk_events
        with open(p, "rb") as fh:
            for _ in range(0, total, step):
                raw = np.fromfile(fh, dtype=np.uint8, count=step)
                n = K.decode_ncaltech(raw, out["x"], out["y"], out["t"], out["p"], state)
                if n:
                    ev = np.empty(n, dtype=EVENT_DTYPE)
                    for k in ("x", "y", "t", "p"):
                        ev[k] = out[k][:n]
                    yield ev

    return EventFile(p, fmt, "N-MNIST / N-Caltech101 40-bit events (x, y, p|t23)", None, "us", "bit",
                     "panoscan numba N-Caltech", count=None, _chunks=chunks)


# -------------------------------------------------------------------------------------------- array formats
def _array_chunks(p: Path, n: int, get: Callable[[str, int, int], np.ndarray], t_unit: str,
                  ) -> Callable[[int], Iterator[np.ndarray]]:
    """Chunks from column getters (x, y, t, p), converting units, coordinates and polarity per chunk."""
    from panoscan.pipeline.readers import _array_unit, _coords, _polarity, _times_us

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        seen: set[int] = set()
        unit = None
        for i in range(0, n, chunk_events):
            j = min(n, i + chunk_events)
            where = f"{p}: events {i}..{j - 1}"
            try:
                t = np.asarray(get("t", i, j))
                if t.dtype.kind not in "fiu":
                    raise PanoScanError(f"{where}: t has dtype {t.dtype}, expected numbers")
                if unit is None:
                    unit = _array_unit(t_unit, t)
                ev = np.empty(j - i, dtype=EVENT_DTYPE)
                ev["t"] = _times_us(t, unit, where)
                ev["x"] = _coords(get("x", i, j), "x", where)
                ev["y"] = _coords(get("y", i, j), "y", where)
                ev["p"] = _polarity(get("p", i, j), where, seen)
            except OSError as exc:
                raise PanoScanError(f"{where}: unreadable ({_one_line(exc)}): truncated or corrupt") from None
            yield ev

    return chunks


def _h5_open(p: Path) -> Any:
    import h5py

    try:
        return h5py.File(p, "r")
    except OSError as exc:
        raise PanoScanError(f"{p}: not a readable HDF5 file ({_one_line(exc)})") from None


def _open_event_utils(p: Path, fmt: str, t_unit: str) -> EventFile:
    f = _h5_open(p)
    try:
        g = f.get("events")
        if g is None or not all(k in g for k in ("xs", "ys", "ts", "ps")):
            raise PanoScanError(f"{p}: not event_utils HDF5 (needs /events/xs, ys, ts, ps)")
        lens = {k: g[k].shape for k in ("xs", "ys", "ts", "ps")}
        if len(set(lens.values())) != 1 or len(next(iter(lens.values()))) != 1:
            raise PanoScanError(f"{p}: /events/xs, ys, ts, ps must be 1-D of one length, got {lens}")
        n = int(g["ts"].shape[0])
        size = None
        if "sensor_resolution" in f.attrs:
            r = np.asarray(f.attrs["sensor_resolution"]).reshape(-1)
            if r.size >= 2:
                size = (int(r[1]), int(r[0]))  # event_utils stores (height, width)
        unit = "s" if g["ts"].dtype.kind == "f" and t_unit == "auto" else t_unit
    finally:
        f.close()
    cols = {"x": "xs", "y": "ys", "t": "ts", "p": "ps"}
    chunks = _h5_column_chunks(p, lambda f: f["events"], cols, n, unit)
    return EventFile(p, fmt, "/events/{xs,ys,ts,ps}", size, unit if unit != "auto" else "us", "0/1 or -1/+1",
                     "h5py", count=n, header={"sensor_resolution_hw": list(size[::-1]) if size else None},
                     _chunks=chunks)


def _h5_column_chunks(p: Path, group: Callable[[Any], Any], cols: dict[str, str], n: int, unit: str
                      ) -> Callable[[int], Iterator[np.ndarray]]:
    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        f = _h5_open(p)
        try:
            g = group(f)
            yield from _array_chunks(p, n, lambda k, i, j: g[cols[k]][i:j], unit)(chunk_events)
        finally:
            f.close()

    return chunks


def _open_v2e_hdf5(p: Path, fmt: str, t_unit: str) -> EventFile:
    f = _h5_open(p)
    try:
        name = next((k for k in ("events", "event") if k in f and getattr(f[k], "ndim", 0) == 2), None)
        if name is None or f[name].shape[1] != 4:
            raise PanoScanError(f"{p}: not a v2e HDF5 file (needs an (N, 4) dataset /events with columns t x y p)")
        n = int(f[name].shape[0])
        unit = t_unit if t_unit != "auto" else ("us" if f[name].dtype.kind in "iu" else "auto")
    finally:
        f.close()
    col = {"t": 0, "x": 1, "y": 2, "p": 3}

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        f = _h5_open(p)
        try:
            d = f[name]
            cache: dict[tuple[int, int], np.ndarray] = {}

            def get(k: str, i: int, j: int) -> np.ndarray:
                if (i, j) not in cache:
                    cache.clear()
                    cache[(i, j)] = d[i:j]
                return cache[(i, j)][:, col[k]]

            yield from _array_chunks(p, n, get, unit)(chunk_events)
        finally:
            f.close()

    return EventFile(p, fmt, f"/{name} (N, 4) columns t x y p", None, unit if unit != "auto" else "us",
                     "0/1 or -1/+1", "h5py", count=n, _chunks=chunks)


def _load_npy(p: Path) -> np.ndarray:
    try:
        return np.load(p, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise PanoScanError(f"{p}: not a readable .npy file ({_one_line(exc)}): truncated or corrupt") from None


def _open_v2e_npy(p: Path, fmt: str, t_unit: str) -> EventFile:
    arr = _load_npy(p)
    if arr.dtype.names is not None or arr.ndim != 2 or arr.shape[1] != 4:
        raise PanoScanError(f"{p}: not a v2e (N, 4) array (columns t x y p), got dtype {arr.dtype} shape {arr.shape}")
    col = {"t": 0, "x": 1, "y": 2, "p": 3}
    n = int(arr.shape[0])

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        a = _load_npy(p)
        yield from _array_chunks(p, n, lambda k, i, j: np.asarray(a[i:j, col[k]]), t_unit)(chunk_events)

    unit = t_unit if t_unit != "auto" else ("us" if arr.dtype.kind in "iu" else "auto")
    return EventFile(p, fmt, "(N, 4) array, columns t x y p", None, unit if unit != "auto" else "s or us (auto)",
                     "0/1 or -1/+1", "numpy (memory-mapped)", count=n, _chunks=chunks)


def _open_plain(p: Path, fmt: str, t_unit: str) -> EventFile:
    """The text / hdf5 / npy layouts of :mod:`panoscan.pipeline.readers`.

    A structured .npy is memory-mapped in chunks; HDF5 and text are read whole by that module, then chunked.
    """
    from panoscan.pipeline import readers as R

    if fmt == "npy" and p.suffix.lower() != ".npz":
        arr = _load_npy(p)
        fields = set(arr.dtype.names or ())
        names = {k: R._pick(fields, al) for k, al in (("x", R._X), ("y", R._Y), ("t", R._T), ("p", R._P))}
        if arr.ndim != 1 or not all(names.values()):
            raise PanoScanError(f"{p}: expected a 1-D structured array with fields x, y, t, p, got dtype "
                                f"{arr.dtype} shape {arr.shape}")
        n = int(arr.shape[0])

        def chunks(chunk_events: int) -> Iterator[np.ndarray]:
            a = _load_npy(p)
            yield from _array_chunks(p, n, lambda k, i, j: np.asarray(a[names[k]][i:j]), t_unit)(chunk_events)

        return EventFile(p, fmt, f"structured ({', '.join(arr.dtype.names)})", None, t_unit, "0/1 or -1/+1",
                         "numpy (memory-mapped)", count=n, _chunks=chunks)
    rec = R.read_events(p, t_unit=t_unit)

    def whole(chunk_events: int) -> Iterator[np.ndarray]:
        ev = rec.events.copy()
        ev["t"] += rec.t_offset_us
        for i in range(0, len(ev), chunk_events):
            yield ev[i:i + chunk_events]

    return EventFile(p, rec.format, rec.layout, rec.size, rec.t_unit, rec.polarity_encoding,
                     "panoscan.pipeline.readers (whole file)", count=rec.num_events, _chunks=whole)


# ------------------------------------------------------------------------------------------- normalising
@dataclass
class StreamStats:
    """What :func:`normalise_events` saw (filled as the stream is consumed).

    Attributes:
        events: events passed on.
        positive: of which p = +1.
        t_offset_us: the file-time of t = 0 (the earliest event).
        t_last_us: the last event's t (from t = 0).
        resorted: events that came before an earlier-listed event's time (sorted back into place).
        max_lateness_us: the largest such step back in time.
        bounds: (max x, max y) seen.
    """

    events: int = 0
    positive: int = 0
    t_offset_us: int | None = None
    t_last_us: int = 0
    resorted: int = 0
    max_lateness_us: int = 0
    bounds: tuple[int, int] = (0, 0)


def normalise_events(src: EventFile, *, size: tuple[int, int] | None = None, order: str = "sort",
                     reorder_window_us: int = 100_000, chunk_events: int = _DEFAULT_CHUNK,
                     stats: StreamStats | None = None) -> Iterator[np.ndarray]:
    """Yield ``src``'s events in the PanoScan convention: t from the earliest event, sorted, inside the sensor.

    Events out of time order are stable-sorted back into place (``order="sort"``, counted in
    ``stats.resorted``) as long as none is later than ``reorder_window_us`` behind the latest event before
    it (memory holds one window of events); ``order="refuse"`` stops at the first one.

    Args:
        src: an opened file (:func:`open_event_file`).
        size: the sensor (width, height) to check coordinates against (default: the file's own, if any).
        order: ``"sort"`` or ``"refuse"``.
        reorder_window_us: how far back in time an event may arrive and still be sorted into place.
        chunk_events: events read per chunk.
        stats: filled as the stream is consumed.

    Raises:
        PanoScanError: an event outside the sensor, out of order (refused, or beyond the window), no events,
            or the file's own decoding errors; each names the file and the event index.
    """
    if order not in ORDER_POLICIES:
        raise unknown_name("order policy (--unsorted)", order, list(ORDER_POLICIES))
    if int(reorder_window_us) < 0:
        raise PanoScanError(f"reorder_window_us must be >= 0, got {reorder_window_us}")
    st = stats if stats is not None else StreamStats()
    wh = size if size is not None else src.size
    window = int(reorder_window_us)
    p = src.path
    held = np.empty(0, dtype=EVENT_DTYPE)
    emitted_t = None  # last emitted time (file time base)
    last_in = None  # time of the previous event in file order
    run_max = None  # latest time seen so far in file order
    idx = 0  # file-order index of the chunk's first event
    mx, my = 0, 0

    def out(ev: np.ndarray) -> np.ndarray:
        nonlocal emitted_t
        if st.t_offset_us is None:
            st.t_offset_us = int(ev["t"][0])
        emitted_t = int(ev["t"][-1])
        res = ev.copy() if ev.base is not None else ev
        res["t"] -= st.t_offset_us
        st.events += len(res)
        st.positive += int(np.count_nonzero(res["p"] > 0))
        st.t_last_us = int(res["t"][-1])
        return res

    for ev in src.chunks(chunk_events):
        n = len(ev)
        if n == 0:
            continue
        t = ev["t"]
        if wh is not None:
            for name, lim, dim in (("x", wh[0], "width"), ("y", wh[1], "height")):
                a = ev[name]
                if int(a.max()) >= lim:
                    k = int(np.argmax(a >= lim))
                    raise PanoScanError(f"{p}: event {idx + k}: {name} = {int(a[k])} outside the sensor "
                                        f"(0 <= {name} < {dim} {lim}); give the right --sensor / --size")
        mx, my = max(mx, int(ev["x"].max())), max(my, int(ev["y"].max()))
        # order, in file order: an event is late when it is before the latest time listed before it
        prev_max = np.maximum.accumulate(t)
        if run_max is not None:
            prev_max = np.maximum(prev_max, run_max)
        before = np.empty(n, dtype=np.int64)
        before[0] = run_max if run_max is not None else t[0]
        before[1:] = prev_max[:-1]
        late = t < before
        if late.any():
            k = int(np.argmax(late))
            gap = int((before - t)[late].max())
            if order == "refuse":
                prev = int(before[k])
                raise PanoScanError(f"{p}: event {idx + k}: t = {int(t[k])} us is before an earlier event's "
                                    f"t = {prev} us (the file is not sorted by time; import with --unsorted sort "
                                    "to sort it)")
            st.resorted += int(np.count_nonzero(late))
            st.max_lateness_us = max(st.max_lateness_us, gap)
            if emitted_t is not None and int(t[late].min()) < emitted_t:
                k = int(np.argmax(late & (t < emitted_t)))
                raise PanoScanError(f"{p}: event {idx + k}: t = {int(t[k])} us arrives more than the reorder window "
                                    f"({window} us, --reorder-window-us) after later events: cannot sort it in a "
                                    "bounded stream; raise the window")
        run_max = int(prev_max[-1])
        last_in = int(t[-1])
        idx += n
        if order == "refuse":
            yield out(ev)
            continue
        merged = np.concatenate([held, ev]) if len(held) else ev
        if late.any() or (len(held) and int(ev["t"][0]) < int(held["t"][-1])):
            merged = merged[np.argsort(merged["t"], kind="stable")]
        cut = int(np.searchsorted(merged["t"], run_max - window, side="right"))
        if cut:
            yield out(merged[:cut])
        held = merged[cut:].copy() if cut < len(merged) else np.empty(0, dtype=EVENT_DTYPE)
    if len(held):
        yield out(held)
    del last_in
    st.bounds = (mx, my)
    if st.events == 0:
        raise PanoScanError(f"{p}: no events")


def read_event_file(path: str | os.PathLike[str], *, format: str = "auto", t_unit: str = "auto",
                    size: tuple[int, int] | None = None, order: str = "sort",
                    reorder_window_us: int = 100_000) -> tuple[np.ndarray, EventFile, StreamStats]:
    """The whole file in memory (tests, small files): (events from t = 0, the opened file, its stats).

    Raises:
        PanoScanError: see :func:`open_event_file` and :func:`normalise_events`.
    """
    src = open_event_file(path, format=format, t_unit=t_unit)
    st = StreamStats()
    parts = list(normalise_events(src, size=size, order=order, reorder_window_us=reorder_window_us, stats=st))
    return np.concatenate(parts), src, st
