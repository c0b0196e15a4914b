"""Recorded trajectory files -> rotation-only trajectories in docs/FORMAT.md's convention (pure core).

The convention everywhere in PanoScan: R(t) camera-to-world, quaternions (w, x, y, z) Hamilton unit, camera
axes OpenCV (x right, y down, z forward), t int64 microseconds. What each reader assumes of its file:

- ``tum`` (TUM RGB-D benchmark): lines ``t tx ty tz qx qy qz qw``; t in seconds (float); the pose of the
  camera's optical frame in the world (camera-to-world, T_wc), quaternion Hamilton in the order **x y z w**.
- ``ecd`` (Event Camera Dataset ``groundtruth.txt``): the same columns as TUM (``timestamp px py pz qx qy qz
  qw``, seconds), camera-to-world from motion capture, quaternion **x y z w**.
- ``rpg`` (rpg / ECRot synthetic poses): ``sec nsec x y z qx qy qz qw``; t = sec + nsec 1e-9; camera-to-world,
  quaternion **x y z w**.
- ``hdf5``: a PanoScan scene file (or any HDF5) with ``/trajectory/t`` (int64 us) and ``/trajectory/q``
  (N x 4, **w x y z**, camera-to-world): taken as is.

Every text reader skips blank lines and lines starting with ``#`` or ``%``; ``,`` separates like a space.
Camera axes: the files above use OpenCV camera axes; ``camera_axes="opengl"`` (x right, y up, z backward) or
``"flu"`` (ROS body: x forward, y left, z up) converts other files: ``R_ours = R_file C`` with C the
OpenCV-to-file axes rotation. Positions: a rotation-only scan keeps the camera centre fixed, so positions
are ignored when they move less than ``max_translation_m`` (default 0.05 m) from their mean; a file whose
positions move more is refused (naming that bound), since it is not a rotation-only scan.
World frame: ``anchor="file"`` keeps the file's world; ``"first"`` re-expresses every pose in the first
camera's frame (R(0) = I), which puts the scan's start at the panorama centre.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name
from panoscan.geometry.rotations import (
    angular_velocity,
    interpolate_quats,
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
)

__all__ = ["TRAJECTORY_FORMATS", "CAMERA_AXES", "ANCHORS", "PoseFile", "detect_trajectory_format",
           "read_trajectory_file", "resample_poses", "write_tum", "trajectory_from_file"]

#: Formats :func:`read_trajectory_file` reads.
TRAJECTORY_FORMATS: tuple[str, ...] = ("tum", "ecd", "rpg", "hdf5")
#: Camera-axis conventions a file may use (converted to OpenCV).
CAMERA_AXES: tuple[str, ...] = ("opencv", "opengl", "flu")
#: World-frame choices.
ANCHORS: tuple[str, ...] = ("file", "first")
#: Default bound on the camera centre's motion (m) for a rotation-only scan.
MAX_TRANSLATION_M = 0.05
# columns of the OpenCV axes expressed in the file's camera axes: R_ours = R_file @ C
_AXES = {
    "opencv": np.eye(3),
    "opengl": np.diag([1.0, -1.0, -1.0]),  # x right, y up, z backward
    "flu": np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),  # x fwd, y left, z up
}
_CONVENTION = {
    "tum": "TUM: t[s] tx ty tz qx qy qz qw; camera-to-world; quaternion x y z w (Hamilton)",
    "ecd": "ECD groundtruth.txt: t[s] px py pz qx qy qz qw; camera-to-world (mocap); quaternion x y z w",
    "rpg": "rpg poses: sec nsec x y z qx qy qz qw; camera-to-world; quaternion x y z w",
    "hdf5": "PanoScan /trajectory: t[us] int64, q w x y z; camera-to-world",
}


@dataclass(frozen=True, eq=False)
class PoseFile:
    """A trajectory file converted to PanoScan's convention.

    Attributes:
        t_us: int64 [N] strictly increasing times in the file's time base (us).
        q: float64 [N, 4] camera-to-world unit quaternions (w, x, y, z), OpenCV camera axes, sign-continuous.
        path: the file.
        format: one of :data:`TRAJECTORY_FORMATS`.
        convention: how the file's columns were read (order, frame).
        translation_m: largest distance of a position from the positions' mean (0 without positions).
        meta: the conversion's options (camera_axes, anchor, dropped duplicate stamps).
    """

    t_us: np.ndarray
    q: np.ndarray
    path: Path
    format: str
    convention: str
    translation_m: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_us(self) -> int:
        """Last minus first time."""
        return int(self.t_us[-1] - self.t_us[0])


def detect_trajectory_format(path: str | os.PathLike[str]) -> str:
    """``tum``, ``rpg`` or ``hdf5`` by content (8 columns: TUM/ECD, 9 with an integer nsec column: rpg).

    Raises:
        PanoScanError: no such file, or a text file whose first data line has another column count.
    """
    p = Path(path)
    if not p.is_file():
        raise PanoScanError(f"{p}: no such trajectory file")
    with open(p, "rb") as fh:
        head = fh.read(1 << 14)
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    for line in head.decode("utf-8", "replace").splitlines():
        s = line.strip()
        if not s or s.startswith(("#", "%")):
            continue
        toks = s.replace(",", " ").split()
        if len(toks) == 8:
            return "tum"
        if len(toks) == 9:
            return "rpg"
        raise PanoScanError(f"{p}: first data line has {len(toks)} columns; expected 8 (TUM / ECD: t tx ty tz qx qy "
                            "qz qw) or 9 (rpg: sec nsec x y z qx qy qz qw)")
    raise PanoScanError(f"{p}: no data lines")


def _rows(p: Path, ncols: int, fmt: str) -> np.ndarray:
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PanoScanError(f"{p}: cannot read ({' '.join(str(exc).split())})") from None
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith(("#", "%")):
            continue
        toks = s.replace(",", " ").split()
        if len(toks) != ncols:
            raise PanoScanError(f"{p}: line {no}: {len(toks)} columns, expected {ncols} ({_CONVENTION[fmt]})")
        try:
            rows.append([float(v) for v in toks])
        except ValueError:
            raise PanoScanError(f"{p}: line {no}: not numbers: {s[:60]!r}") from None
    if len(rows) < 2:
        raise PanoScanError(f"{p}: {len(rows)} pose(s); a trajectory needs at least 2")
    a = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
        raise PanoScanError(f"{p}: pose {bad}: non-finite values")
    return a


def read_trajectory_file(path: str | os.PathLike[str], *, format: str = "auto", camera_axes: str = "opencv",
                         anchor: str = "file", max_translation_m: float = MAX_TRANSLATION_M) -> PoseFile:
    """Read a trajectory file (module docstring) into camera-to-world (w, x, y, z) OpenCV-axis poses.

    Args:
        path: the file.
        format: ``"auto"`` or one of :data:`TRAJECTORY_FORMATS` (``ecd`` reads as ``tum``).
        camera_axes: the file's camera axes, one of :data:`CAMERA_AXES`.
        anchor: ``"file"`` (keep the file's world frame) or ``"first"`` (R(0) = I).
        max_translation_m: refuse a file whose positions move further than this from their mean.

    Raises:
        PanoScanError: unreadable, wrong columns, fewer than 2 poses, non-finite values, a zero quaternion,
            times not increasing, or positions beyond ``max_translation_m`` (the bound is named).
    """
    p = Path(path)
    fmt = detect_trajectory_format(p) if format == "auto" else format
    if fmt not in TRAJECTORY_FORMATS:
        raise unknown_name("trajectory format", fmt, ["auto", *TRAJECTORY_FORMATS])
    if camera_axes not in CAMERA_AXES:
        raise unknown_name("camera axes", camera_axes, list(CAMERA_AXES))
    if anchor not in ANCHORS:
        raise unknown_name("trajectory anchor", anchor, list(ANCHORS))
    if not (max_translation_m >= 0):
        raise PanoScanError(f"max_translation_m must be >= 0, got {max_translation_m}")
    if not p.is_file():
        raise PanoScanError(f"{p}: no such trajectory file")
    pos = None
    if fmt == "hdf5":
        t_us, q = _read_hdf5(p)
    else:
        if fmt in ("tum", "ecd"):
            a = _rows(p, 8, fmt)
            t_us = np.rint(a[:, 0] * 1e6).astype(np.int64)
            pos, qxyzw = a[:, 1:4], a[:, 4:8]
        else:
            a = _rows(p, 9, fmt)
            if np.any(a[:, 1] != np.round(a[:, 1])) or np.any(a[:, 1] < 0) or np.any(a[:, 1] >= 1e9):
                raise PanoScanError(f"{p}: column 2 must be integer nanoseconds 0..999999999 "
                                    f"({_CONVENTION['rpg']})")
            t_us = a[:, 0].astype(np.int64) * 1_000_000 + np.rint(a[:, 1] / 1000.0).astype(np.int64)
            pos, qxyzw = a[:, 2:5], a[:, 5:9]
        q = qxyzw[:, [3, 0, 1, 2]]
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-6):
        raise PanoScanError(f"{p}: pose {int(np.argmax(norms < 1e-6))}: zero quaternion")
    q = q / norms[:, None]
    d = np.diff(t_us)
    dropped = 0
    if np.any(d < 0):
        k = int(np.argmax(d < 0)) + 1
        raise PanoScanError(f"{p}: pose {k}: time {int(t_us[k])} us is before the previous pose's "
                            f"{int(t_us[k - 1])} us (times must increase)")
    if np.any(d == 0):  # repeated stamps (a logger writing the same pose twice): keep the first
        keep = np.concatenate([[True], d > 0])
        dropped = int(np.count_nonzero(~keep))
        t_us, q = t_us[keep], q[keep]
        pos = pos[keep] if pos is not None else None
    if len(t_us) < 2:
        raise PanoScanError(f"{p}: fewer than 2 distinct pose times")
    moved = 0.0
    if pos is not None:
        moved = float(np.max(np.linalg.norm(pos - pos.mean(axis=0), axis=1)))
        if moved > max_translation_m:
            raise PanoScanError(f"{p}: the camera centre moves up to {moved:.4g} m from its mean position, more "
                                f"than the rotation-only bound max_translation_m = {max_translation_m:g} m: not a "
                                "rotation-only scan (raise the bound to accept it and ignore the translation)")
    C = _AXES[camera_axes]
    if camera_axes != "opencv":
        q = quat_multiply(q, np.broadcast_to(matrix_to_quat(C), q.shape))
    if anchor == "first":
        q = quat_multiply(np.broadcast_to(quat_conjugate(q[0]), q.shape), q)
    q = _sign_continuous(quat_normalize(q))
    meta = {"camera_axes": camera_axes, "anchor": anchor, "duplicate_stamps_dropped": dropped,
            "max_translation_m": float(max_translation_m), "positions": "ignored" if pos is not None else "none"}
    return PoseFile(t_us=t_us, q=q, path=p, format=fmt, convention=_CONVENTION[fmt], translation_m=moved,
                    meta=meta)


def _read_hdf5(p: Path) -> tuple[np.ndarray, np.ndarray]:
    import h5py

    try:
        with h5py.File(p, "r") as f:
            if "trajectory/t" not in f or "trajectory/q" not in f:
                raise PanoScanError(f"{p}: no /trajectory/t and /trajectory/q ({_CONVENTION['hdf5']})")
            t = np.asarray(f["trajectory/t"][()])
            q = np.asarray(f["trajectory/q"][()], dtype=np.float64)
    except OSError as exc:
        raise PanoScanError(f"{p}: not a readable HDF5 file ({' '.join(str(exc).split())})") from None
    if t.ndim != 1 or t.dtype.kind not in "iu" or q.shape != (t.shape[0], 4) or len(t) < 2:
        raise PanoScanError(f"{p}: /trajectory/t must be int [N >= 2] and /trajectory/q [N, 4]; got {t.dtype} "
                            f"{t.shape}, {q.shape}")
    if not np.all(np.isfinite(q)):
        raise PanoScanError(f"{p}: /trajectory/q has non-finite values")
    return t.astype(np.int64), q


def _sign_continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions are in the same hemisphere (q and -q are one rotation)."""
    out = q.copy()
    flips = np.cumsum(np.einsum("ij,ij->i", out[1:], out[:-1]) < 0) % 2
    out[1:][flips == 1] *= -1.0
    return out


def resample_poses(t_us: np.ndarray, q: np.ndarray, *, rate_hz: float = 1000.0, time_scale: float = 1.0,
                   start_at_zero: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slerp a trajectory onto a regular grid (docs/FORMAT.md: >= 1 kHz), optionally time-scaled.

    Args:
        t_us: int [N] strictly increasing times.
        q: [N, 4] unit quaternions (w, x, y, z).
        rate_hz: output rate (>= 1000).
        time_scale: the output runs ``time_scale`` times as long (2 = half speed); > 0.
        start_at_zero: shift the output to start at t = 0.

    Returns:
        (t int64 [M], q float64 [M, 4], world-frame angular velocity float64 [M, 3] rad/s); the grid covers
        [0, scaled duration] with the last sample at its end.

    Raises:
        PanoScanError: a rate below 1 kHz, a non-positive time scale, or a trajectory slerp refuses.
    """
    if not (np.isfinite(rate_hz) and rate_hz >= 1000.0):
        raise PanoScanError(f"trajectory rate must be >= 1000 Hz, got {rate_hz}")
    if not (np.isfinite(time_scale) and time_scale > 0):
        raise PanoScanError(f"time_scale must be > 0, got {time_scale}")
    t = np.asarray(t_us, dtype=np.int64)
    rel = (t - t[0]).astype(np.float64) * float(time_scale)
    src_t = np.rint(rel).astype(np.int64)
    if np.any(np.diff(src_t) <= 0):
        raise PanoScanError(f"time_scale {time_scale} merges pose times closer than 1 us; use a larger one")
    step = 1e6 / float(rate_hz)
    n = int(np.floor(src_t[-1] / step + 1e-9)) + 1
    grid = np.rint(np.arange(n) * step).astype(np.int64)
    if grid[-1] < src_t[-1]:
        grid = np.append(grid, src_t[-1])
    qq = interpolate_quats(src_t, np.asarray(q, dtype=np.float64), grid)
    qq = _sign_continuous(quat_normalize(qq))
    omega = angular_velocity(grid, qq, "world")
    if not start_at_zero:
        grid = grid + t[0]
    return grid, qq, omega


def write_tum(path: str | os.PathLike[str], t_us: np.ndarray, q: np.ndarray,
              positions: np.ndarray | None = None) -> Path:
    """Write a TUM file (``t tx ty tz qx qy qz qw``, t in seconds) from camera-to-world (w, x, y, z) poses.

    Raises:
        PanoScanError: shapes that do not match.
    """
    t = np.asarray(t_us, dtype=np.int64)
    qq = np.asarray(q, dtype=np.float64)
    if qq.shape != (t.shape[0], 4):
        raise PanoScanError(f"write_tum: q must be [{t.shape[0]}, 4], got {qq.shape}")
    pos = np.zeros((t.shape[0], 3)) if positions is None else np.asarray(positions, dtype=np.float64)
    if pos.shape != (t.shape[0], 3):
        raise PanoScanError(f"write_tum: positions must be [{t.shape[0]}, 3], got {pos.shape}")
    p = Path(path)
    with open(p, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes)\n")
        for k in range(t.shape[0]):
            w, x, y, z = qq[k]
            fh.write(f"{t[k] // 1_000_000}.{t[k] % 1_000_000:06d} {pos[k, 0]:.9g} {pos[k, 1]:.9g} {pos[k, 2]:.9g} "
                     f"{x:.12f} {y:.12f} {z:.12f} {w:.12f}\n")
    return p


def trajectory_from_file(path: str | os.PathLike[str], *, rate_hz: float = 1000.0, time_scale: float = 1.0,
                         format: str = "auto", camera_axes: str = "opencv", anchor: str = "file",
                         max_translation_m: float = MAX_TRANSLATION_M) -> Any:
    """A :class:`panoscan.trajectories.Trajectory` re-playing a recorded file (``generate --scan file:PATH``).

    The file's poses (:func:`read_trajectory_file`) slerped onto a ``rate_hz`` grid from t = 0, ``time_scale``
    times slower (2 = half speed); its world-frame angular velocity by finite differences.

    Raises:
        PanoScanError: see :func:`read_trajectory_file` and :func:`resample_poses`.
    """
    import hashlib

    from panoscan.trajectories import Trajectory

    pf = read_trajectory_file(path, format=format, camera_axes=camera_axes, anchor=anchor,
                              max_translation_m=float(max_translation_m))
    t, q, w = resample_poses(pf.t_us, pf.q, rate_hz=float(rate_hz), time_scale=float(time_scale))
    sha = hashlib.sha256(pf.path.read_bytes()).hexdigest()
    params = {"preset": "file", "path": str(pf.path.resolve()), "sha256": sha, "format": pf.format,
              "convention": pf.convention, "poses": int(len(pf.t_us)), "time_scale": float(time_scale),
              "rate_hz": float(rate_hz), "camera_axes": camera_axes, "anchor": anchor,
              "translation_m": pf.translation_m, "t0_us": int(pf.t_us[0])}
    return Trajectory(t_us=t, q=q, omega=w, preset="file", params=params)
