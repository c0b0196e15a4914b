"""Byte-stream event decoders: iniVation AEDAT 4.0, Prophesee RAW (EVT 2.0 / 3.0), N-MNIST / N-Caltech ``.bin``.

Part of :mod:`panoscan.pipeline.event_formats` (which detects the format and calls the ``open_*`` here); each
opener returns an :class:`~panoscan.pipeline._event_file.EventFile` whose chunks are read block by block, and
errors name the byte offset.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.events import EVENT_DTYPE
from panoscan.pipeline._event_file import EventFile, one_line

__all__ = ["AEDAT4_MAGIC", "open_aedat4", "open_ncaltech", "open_raw", "raw_encoding", "raw_header_text"]

#: The first bytes of an AEDAT 4.0 file.
AEDAT4_MAGIC = b"#!AER-DAT4.0"
# Prophesee sensor generations -> (width, height) when the header names no geometry
_PROPHESEE_SIZES = (("gen41", (1280, 720)), ("imx636", (1280, 720)), ("gen4", (1280, 720)),
                    ("imx646", (1280, 720)), ("gen31", (640, 480)), ("gen3", (640, 480)), ("imx8", (320, 320)),
                    ("genx320", (320, 320)))


# --------------------------------------------------------------------------------------------- RAW header
def raw_header_text(head: bytes) -> str:
    """The leading ``%`` lines of a Prophesee RAW file (up to ``% end``), newline-joined."""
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


def raw_encoding(hdr: str) -> str | None:
    """``"evt2"`` / ``"evt3"`` as a RAW header states it (``% evt 3.0`` or ``% format EVT3``), else None."""
    low = hdr.lower()
    if re.search(r"^% *evt +3\.0", low, re.M) or re.search(r"^% *format +evt3", low, re.M):
        return "evt3"
    if re.search(r"^% *evt +2\.0", low, re.M) or re.search(r"^% *format +evt2", low, re.M):
        return "evt2"
    return None


# ----------------------------------------------------------------------------------------------- AEDAT 4
def open_aedat4(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open an AEDAT 4.0 file (its header checked here first: the Rust decoder panics on a short one)."""
    try:
        import aedat
    except ImportError:
        raise PanoScanError(f"{p}: AEDAT 4 needs the `aedat` package: pip install 'panoscan[formats]' "
                            "(or pip install aedat)") from None
    total = p.stat().st_size
    with open(p, "rb") as fh:  # magic, then a little-endian int32 header size and the header itself
        magic = fh.read(len(AEDAT4_MAGIC) + 2)
        if not magic.startswith(AEDAT4_MAGIC):
            raise PanoScanError(f"{p}: byte 0: not AEDAT 4.0 (the file must start with {AEDAT4_MAGIC.decode()!r})")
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
        raise PanoScanError(f"{p}: not a readable AEDAT 4 file ({one_line(exc)})") from None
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
                                f"({one_line(exc)}): truncated or corrupt") from None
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
def open_raw(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open a Prophesee RAW file as ``fmt`` (``evt2`` / ``evt3``), read block by block (RSS stays one block)."""
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    hdr = raw_header_text(head)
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
    stated = raw_encoding(hdr)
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
def open_ncaltech(p: Path, fmt: str, t_unit: str) -> EventFile:
    """Open an N-MNIST / N-Caltech101 ``.bin`` (5-byte events, no sensor size), read block by block."""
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

