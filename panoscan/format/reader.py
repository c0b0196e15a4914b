"""The lazy scene-file reader (docs/FORMAT.md): nothing but metadata is read until asked for."""


from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import FormatError, PanoScanError
from panoscan.events import EVENT_DTYPE
from panoscan.format._common import (
    EVENT_FIELDS,
    _check_schema,
    _decode_attrs,
    _json_default,
    _one_line,
    _open_h5,
    _plain,
)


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


#: Attributes a scene's content digest leaves out: when and by which code the file was written (provenance),
#: not what it holds. The content version and every configuration are in the other attributes.
VOLATILE_ATTRS = ("created", "git_hash", "panoscan_version", "versions", "machine")


def content_digest(path: str | os.PathLike[str], *, block_rows: int = 1 << 20) -> str:
    """SHA-256 of what a scene file holds, not of its bytes: every dataset and every non-volatile attribute.

    Two generate runs of one config write files whose bytes differ (each stores its creation time, and HDF5
    is free to lay chunks out differently), but whose events, ground truth, trajectory, calibration and
    configuration are equal: their digests are equal. The digest hashes, in sorted name order, each
    dataset's name, dtype, shape and values (read ``block_rows`` rows at a time), then each attribute but
    :data:`VOLATILE_ATTRS` (name and raw stored value) of the file and of its groups and datasets.
    The file's sha256 stays the integrity check; this is the identity that results are keyed by.

    Raises:
        PanoScanError: the file cannot be read as HDF5.
    """
    import hashlib

    import h5py

    h = hashlib.sha256()

    def update_attrs(obj: Any, where: str) -> None:
        for k in sorted(obj.attrs):
            if k in VOLATILE_ATTRS:
                continue
            v = np.asarray(obj.attrs[k])
            h.update(f"@{where}:{k}:{v.dtype.str}:{v.shape}\n".encode())
            h.update(v.tobytes() if v.dtype.kind not in "OU" else repr(v.tolist()).encode())

    try:
        with h5py.File(path, "r") as f:
            names: list[str] = []
            f.visit(names.append)
            update_attrs(f, "/")
            for name in sorted(names):
                obj = f[name]
                update_attrs(obj, name)
                if not isinstance(obj, h5py.Dataset):
                    continue
                h.update(f"#{name}:{obj.dtype.str}:{obj.shape}\n".encode())
                if obj.shape == ():
                    h.update(np.asarray(obj[()]).tobytes())
                    continue
                for i in range(0, obj.shape[0], block_rows):
                    h.update(np.ascontiguousarray(obj[i:i + block_rows]).tobytes())
    except OSError as exc:
        raise PanoScanError(f"{path}: cannot read as a scene file ({_one_line(exc)})") from None
    return h.hexdigest()
