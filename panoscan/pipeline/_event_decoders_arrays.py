"""Array event decoders: event_utils HDF5, v2e (N, 4) HDF5 / .npy, and the plain layouts of the readers.

Part of :mod:`panoscan.pipeline.event_formats` (which detects the format and calls the ``open_*`` here); each
opener returns an :class:`~panoscan.pipeline._event_file.EventFile` whose chunks are sliced from the columns
(memory-mapped or HDF5 slices), and errors name the event index.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.events import EVENT_DTYPE
from panoscan.pipeline._event_file import EventFile, one_line

__all__ = ["detect_hdf5", "h5_open", "load_npy", "open_event_utils", "open_plain", "open_v2e_hdf5",
           "open_v2e_npy"]


def detect_hdf5(p: Path) -> str:
    """Which HDF5 layout ``p`` holds: ``event_utils``, ``v2e-hdf5`` or the plain ``hdf5`` of the readers."""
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
        raise PanoScanError(f"{p}: not a readable HDF5 file ({one_line(exc)})") from None
    return "hdf5"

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
                raise PanoScanError(f"{where}: unreadable ({one_line(exc)}): truncated or corrupt") from None
            yield ev

    return chunks


def h5_open(p: Path) -> Any:
    """Open ``p`` read-only with h5py; an unreadable file is a one-line :class:`PanoScanError`."""
    import h5py

    try:
        return h5py.File(p, "r")
    except OSError as exc:
        raise PanoScanError(f"{p}: not a readable HDF5 file ({one_line(exc)})") from None


def open_event_utils(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open event_utils HDF5 (``/events/xs, ys, ts, ps``; sensor size from ``sensor_resolution``)."""
    f = h5_open(p)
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
        f = h5_open(p)
        try:
            g = group(f)
            yield from _array_chunks(p, n, lambda k, i, j: g[cols[k]][i:j], unit)(chunk_events)
        finally:
            f.close()

    return chunks


def open_v2e_hdf5(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open v2e's HDF5 (an (N, 4) ``/events`` dataset, columns t x y p)."""
    f = h5_open(p)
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
        f = h5_open(p)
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


def load_npy(p: Path) -> np.ndarray:
    """Memory-map a .npy (no pickles); an unreadable file is a one-line :class:`PanoScanError`."""
    try:
        return np.load(p, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise PanoScanError(f"{p}: not a readable .npy file ({one_line(exc)}): truncated or corrupt") from None


def open_v2e_npy(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open an (N, 4) .npy array (columns t x y p), memory-mapped and read in chunks."""
    arr = load_npy(p)
    if arr.dtype.names is not None or arr.ndim != 2 or arr.shape[1] != 4:
        raise PanoScanError(f"{p}: not a v2e (N, 4) array (columns t x y p), got dtype {arr.dtype} shape {arr.shape}")
    col = {"t": 0, "x": 1, "y": 2, "p": 3}
    n = int(arr.shape[0])

    def chunks(chunk_events: int) -> Iterator[np.ndarray]:
        a = load_npy(p)
        yield from _array_chunks(p, n, lambda k, i, j: np.asarray(a[i:j, col[k]]), t_unit)(chunk_events)

    unit = t_unit if t_unit != "auto" else ("us" if arr.dtype.kind in "iu" else "auto")
    return EventFile(p, fmt, "(N, 4) array, columns t x y p", None, unit if unit != "auto" else "s or us (auto)",
                     "0/1 or -1/+1", "numpy (memory-mapped)", count=n, _chunks=chunks)


def open_plain(p: Path, fmt: str, t_unit: str) -> EventFile:
    """The text / hdf5 / npy layouts of :mod:`panoscan.pipeline.readers`.

    A structured .npy is memory-mapped in chunks; HDF5 and text are read whole by that module, then chunked.
    """
    from panoscan.pipeline import readers as R

    if fmt == "npy" and p.suffix.lower() != ".npz":
        arr = load_npy(p)
        fields = set(arr.dtype.names or ())
        names = {k: R._pick(fields, al) for k, al in (("x", R._X), ("y", R._Y), ("t", R._T), ("p", R._P))}
        if arr.ndim != 1 or not all(names.values()):
            raise PanoScanError(f"{p}: expected a 1-D structured array with fields x, y, t, p, got dtype "
                                f"{arr.dtype} shape {arr.shape}")
        n = int(arr.shape[0])

        def chunks(chunk_events: int) -> Iterator[np.ndarray]:
            a = load_npy(p)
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

