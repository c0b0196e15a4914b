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

The decoders live in one module per family (:mod:`panoscan.pipeline._event_decoders_binary`,
:mod:`panoscan.pipeline._event_decoders_arrays`); :class:`EventFile` in :mod:`panoscan.pipeline._event_file`.
This module is the public entry point and re-exports it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from panoscan.errors import PanoScanError, unknown_name
from panoscan.events import EVENT_DTYPE
from panoscan.pipeline._event_decoders_arrays import (
    detect_hdf5,
    load_npy,
    open_event_utils,
    open_plain,
    open_v2e_hdf5,
    open_v2e_npy,
)
from panoscan.pipeline._event_decoders_binary import (
    AEDAT4_MAGIC,
    open_aedat4,
    open_ncaltech,
    open_raw,
    raw_encoding,
    raw_header_text,
)
from panoscan.pipeline._event_file import DEFAULT_CHUNK, EventFile

__all__ = ["EVENT_FORMATS", "ORDER_POLICIES", "EventFile", "StreamStats", "detect_event_format",
           "open_event_file", "normalise_events", "read_event_file"]

#: Formats :func:`open_event_file` reads (``"auto"`` recognises them by content).
EVENT_FORMATS: tuple[str, ...] = ("aedat4", "evt2", "evt3", "event_utils", "v2e-hdf5", "v2e-npy", "ncaltech",
                                  "hdf5", "npy", "text")
#: What :func:`normalise_events` does with events out of time order.
ORDER_POLICIES: tuple[str, ...] = ("sort", "refuse")
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_NPY_MAGIC = b"\x93NUMPY"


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
        return detect_hdf5(p)
    if head.startswith(_NPY_MAGIC):
        arr = load_npy(p)
        return "v2e-npy" if arr.dtype.names is None else "npy"
    if head.startswith(AEDAT4_MAGIC):
        return "aedat4"
    if head.startswith(b"#!AER-DAT"):
        raise PanoScanError(f"{p}: AEDAT 2/3 (jAER / cAER) is not supported; convert it with jAER or dv to AEDAT 4 "
                            "or HDF5")
    if head.startswith(b"%"):
        hdr = raw_header_text(head)
        evt = raw_encoding(hdr)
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
    opener = {"aedat4": open_aedat4, "evt2": open_raw, "evt3": open_raw, "event_utils": open_event_utils,
              "v2e-hdf5": open_v2e_hdf5, "v2e-npy": open_v2e_npy, "ncaltech": open_ncaltech,
              "hdf5": open_plain, "npy": open_plain, "text": open_plain}[fmt]
    return opener(p, fmt, t_unit)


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
                     reorder_window_us: int = 100_000, chunk_events: int = DEFAULT_CHUNK,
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
