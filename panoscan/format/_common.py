"""What the scene-file writer, reader and validator share (docs/FORMAT.md).

The schema constants, the attribute encoding, ``ms_to_idx``, opening a file and its checksum.
"""


from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import FormatError, PanoScanError
from panoscan.events import EVENT_DTYPE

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
