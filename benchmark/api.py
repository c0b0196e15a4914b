"""The method API: what a reconstruction method sees (:class:`Scene`) and returns (:class:`Reconstruction`).

A method is a plugin class (registry group ``methods``) deriving from :class:`Method`. It declares its
capabilities as class attributes, never by name: ``requires`` (extras), ``uses_gt_poses`` (whether it may
read the ground-truth trajectory; the leaderboard marks such rows) and a frozen dataclass ``Config``.
The harness builds it once per scene (in a child process), calls :meth:`Method.setup`, then
:meth:`Method.reconstruct` and validates the result with :meth:`Reconstruction.validated`.

Ground truth is out of a method's reach through this API: :class:`Scene` exposes events, calibration and
the panorama shape, and the trajectory only to methods that declare ``uses_gt_poses = True``; the ground-truth
luma and mask are never exposed. The scene file's root attributes are filtered too (:data:`PUBLIC_ATTRS`):
a method sees only what a real capture would know about itself (its id, split, sensor, whether it is a real
capture), never the scan parameters, the generation config, seeds, the source panorama's metadata or the
simulator parameters drawn for the scene. The guard is against accidental use: a method runs in-process
with the scene's path, so deliberately opening the file behind the API is against the rules, not impossible.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from panoscan.config import from_dict, to_dict
from panoscan.errors import PanoScanError
from panoscan.plugins import EXTRA_MODULES, EmptyConfig, Plugin, check_requires

__all__ = ["Method", "Scene", "Reconstruction", "ReconstructionError", "GTPoseAccessError", "EmptyConfig",
           "timer", "check_requires", "EXTRA_MODULES", "PUBLIC_ATTRS", "GT_POSE_ATTRS"]

#: Root attributes every method may read through :attr:`Scene.attrs`: what a real capture knows about
#: itself. Left out on purpose: ``scan`` / ``scan_preset`` (the trajectory's parameters), ``seed``,
#: ``scene_index``, ``simulator_seed``, ``generate_config``, ``config_hash`` (enough to regenerate the ground
#: truth), ``source`` (the panorama's id and metadata), ``simulator`` (the thresholds and noise drawn for this
#: scene: the sensor model's ground truth; a real capture knows only its nominal biases, which the sensor
#: preset implies), ``renderer``, ``y_white``, ``white_level``, ``frames_rendered`` and provenance fields.
PUBLIC_ATTRS: tuple[str, ...] = ("scene_id", "split", "sensor", "sensor_preset", "real", "schema_version")
#: What a method that declares ``uses_gt_poses`` sees in addition: the scan's preset and drawn parameters.
GT_POSE_ATTRS: tuple[str, ...] = ("scan", "scan_preset")

#: Allowed excursion outside [0, 1] before a luma value counts as out of range (then it is clipped).
_RANGE_TOL = 1e-5


class ReconstructionError(PanoScanError):
    """A method returned something that breaks the :class:`Reconstruction` contract."""


class GTPoseAccessError(PanoScanError):
    """A method that does not declare ``uses_gt_poses`` asked for the ground-truth trajectory."""


@contextlib.contextmanager
def timer(name: str, into: dict[str, float]) -> Iterator[None]:
    """Add the wall time of the ``with`` block to ``into[name]`` (seconds; repeated names accumulate)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        into[name] = into.get(name, 0.0) + (time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Reconstruction:
    """What a method returns for one scene.

    Attributes:
        luma: H x W float32 display-referred luma in [0, 1], the docs/FORMAT.md equirectangular mapping.
        mask: H x W bool, True where the method claims a valid value (None means all valid).
        trajectory: the method's estimated ``(t_us int64[N], q float64[N, 4])`` (camera-to-world, w x y z),
            or None when it does not estimate one.
        timings: seconds per named stage (merged with the stages timed by :meth:`Method.stage`).
        extra: JSON-able facts the method wants recorded in the result file.
    """

    luma: np.ndarray
    mask: np.ndarray | None = None
    trajectory: tuple[np.ndarray, np.ndarray] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def validated(self, shape: tuple[int, int]) -> Reconstruction:
        """A checked, normalised copy: float32 luma clipped to [0, 1], bool mask, int64/float64 trajectory.

        Args:
            shape: the scene's panorama shape (H, W).

        Raises:
            ReconstructionError: wrong type, shape or dtype; a non-finite luma value; a luma value outside
                [0, 1] (beyond a 1e-5 tolerance); a malformed trajectory or timings.
        """
        shape = (int(shape[0]), int(shape[1]))
        luma = np.asarray(self.luma)
        if luma.ndim != 2 or luma.shape != shape:
            raise ReconstructionError(f"luma has shape {luma.shape}, expected the panorama shape {shape}")
        if not np.issubdtype(luma.dtype, np.floating):
            raise ReconstructionError(f"luma dtype is {luma.dtype}, expected a float type (float32)")
        finite = np.isfinite(luma)
        if not finite.all():
            raise ReconstructionError(f"luma has {int((~finite).sum())} non-finite values (NaN or inf)")
        lo, hi = float(luma.min()), float(luma.max())
        if lo < -_RANGE_TOL or hi > 1 + _RANGE_TOL:
            raise ReconstructionError(f"luma values span [{lo:.6g}, {hi:.6g}], expected [0, 1]")
        luma = np.clip(luma, 0.0, 1.0).astype(np.float32)

        if self.mask is None:
            mask = np.ones(shape, dtype=bool)
        else:
            m = np.asarray(self.mask)
            if m.shape != shape:
                raise ReconstructionError(f"mask has shape {m.shape}, expected the panorama shape {shape}")
            if m.dtype != bool:
                if not np.issubdtype(m.dtype, np.integer) or not np.isin(m, (0, 1)).all():
                    raise ReconstructionError(f"mask must be bool (or 0/1 integers), got dtype {m.dtype}")
            mask = m.astype(bool)

        traj = None
        if self.trajectory is not None:
            try:
                t_us, q = self.trajectory
            except (TypeError, ValueError):
                raise ReconstructionError("trajectory must be a pair (t_us[N], q[N, 4]) or None") from None
            t_us, q = np.asarray(t_us), np.asarray(q, dtype=np.float64)
            if t_us.ndim != 1 or q.shape != (t_us.shape[0], 4) or t_us.shape[0] < 1:
                raise ReconstructionError(f"trajectory shapes t {t_us.shape}, q {q.shape}: expected (N,), (N, 4)")
            if not np.issubdtype(t_us.dtype, np.integer):
                raise ReconstructionError(f"trajectory t_us dtype is {t_us.dtype}, expected int64 microseconds")
            if np.any(np.diff(t_us.astype(np.int64)) <= 0):  # the rule of every trajectory (metrics, slerp): one pose a time
                raise ReconstructionError("trajectory t_us must be strictly increasing (no repeated times)")
            norms = np.linalg.norm(q, axis=1) if q.size else np.ones(0)
            if not np.all(np.isfinite(q)) or np.any(np.abs(norms - 1) > 1e-3):
                raise ReconstructionError("trajectory q must be finite unit quaternions (w, x, y, z)")
            traj = (t_us.astype(np.int64), q / norms[:, None])

        timings: dict[str, float] = {}
        for key, value in dict(self.timings).items():
            try:
                sec = float(value)
            except (TypeError, ValueError):
                raise ReconstructionError(f"timing {key!r} is {value!r}, expected seconds") from None
            if not np.isfinite(sec) or sec < 0:
                raise ReconstructionError(f"timing {key!r} is {sec}, expected finite seconds >= 0")
            timings[str(key)] = sec
        return Reconstruction(luma=luma, mask=mask, trajectory=traj, timings=timings, extra=dict(self.extra))


# ----------------------------------------------------------------------------------------------------------
class Scene:
    """A method's view of one scene file: events, calibration and panorama shape, never ground-truth images.

    Wraps :class:`panoscan.format.Scene` (opened lazily). Event reads are timed: :attr:`event_io_s` is the
    total time spent in :meth:`events` and :meth:`iter_events`.

    Args:
        path: the scene file (``.h5``).
        pano_shape: the (H, W) the reconstruction must have (the ground truth's shape).
        allow_gt_poses: whether :attr:`trajectory` and :meth:`rotations_at` may be used.
        scene_id: defaults to the file's ``scene_id`` attribute, else the file stem.
        method_name: named in the error a forbidden pose access raises.
    """

    def __init__(self, path: str | Path, *, pano_shape: tuple[int, int], allow_gt_poses: bool = False,
                 scene_id: str | None = None, method_name: str = "this method") -> None:
        self._path = Path(path)
        self._file: Any = None
        self._allow = bool(allow_gt_poses)
        self._method = method_name
        self._pano_shape = (int(pano_shape[0]), int(pano_shape[1]))
        self._scene_id = scene_id
        self.event_io_s = 0.0

    # -- file handling -----------------------------------------------------------------------------------
    @property
    def _f(self) -> Any:
        if self._file is None:
            from panoscan.format import Scene as SceneFile

            self._file = SceneFile(self._path)
        return self._file

    def close(self) -> None:
        """Close the underlying file (reopened on the next access)."""
        if self._file is not None:
            close = getattr(self._file, "close", None)
            if close is not None:
                close()
            self._file = None

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Scene({self.scene_id!r}, pano_shape={self._pano_shape}, gt_poses={self._allow})"

    # -- what every method may use -----------------------------------------------------------------------
    @property
    def scene_id(self) -> str:
        """The scene's identifier."""
        if self._scene_id is None:
            self._scene_id = str(self.attrs.get("scene_id") or self._path.stem)
        return self._scene_id

    @property
    def pano_shape(self) -> tuple[int, int]:
        """(H, W) of the panorama the method must return."""
        return self._pano_shape

    @property
    def attrs(self) -> dict[str, Any]:
        """The root attributes a method may know: :data:`PUBLIC_ATTRS` (+ :data:`GT_POSE_ATTRS` with GT poses).

        A copy (the scene file's ``attrs`` is decoded anew at each access): changing it changes nothing.
        """
        allowed = PUBLIC_ATTRS + (GT_POSE_ATTRS if self._allow else ())
        return {k: v for k, v in self._f.attrs.items() if k in allowed}

    @property
    def camera(self) -> Any:
        """The calibrated camera (:class:`panoscan.geometry.Camera`)."""
        return self._f.camera

    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the sensor."""
        return int(self._f.height), int(self._f.width)

    @property
    def num_events(self) -> int:
        """Number of events in the scene."""
        return int(self._f.num_events)

    @property
    def t_range_us(self) -> tuple[int, int]:
        """(first, last) event time in microseconds."""
        t0, t1 = self._f.t_range_us
        return int(t0), int(t1)

    @property
    def duration(self) -> float:
        """Duration of the event stream in seconds."""
        t0, t1 = self.t_range_us
        return (t1 - t0) * 1e-6

    def events(self, t0_us: int | None = None, t1_us: int | None = None) -> np.ndarray:
        """Events with ``t0_us <= t < t1_us`` (all when both are None), EVENT_DTYPE."""
        t = time.perf_counter()
        try:
            return self._f.events(t0_us, t1_us)
        finally:
            self.event_io_s += time.perf_counter() - t

    def iter_events(self, chunk: int = 1_000_000) -> Iterator[np.ndarray]:
        """The events in chunks of at most ``chunk`` (bounded memory)."""
        it = iter(self._f.iter_events(chunk))
        while True:
            t = time.perf_counter()
            try:
                ev = next(it)
            except StopIteration:
                return
            finally:
                self.event_io_s += time.perf_counter() - t
            yield ev

    # -- ground-truth poses: only for methods that declare them ------------------------------------------
    def _check_poses(self) -> None:
        if not self._allow:
            raise GTPoseAccessError(
                f"{self._method} read the ground-truth trajectory of scene {self.scene_id!r} but does not "
                f"declare uses_gt_poses = True (declare it, and the leaderboard marks the method)")

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth ``(t_us, q)`` (camera-to-world); only when the method declares ``uses_gt_poses``.

        Raises:
            GTPoseAccessError: the method does not declare ``uses_gt_poses``.
        """
        self._check_poses()
        return self._f.trajectory

    def rotations_at(self, t_us: np.ndarray) -> np.ndarray:
        """Ground-truth rotations ``[M, 3, 3]`` at the given times (slerp); only with ``uses_gt_poses``.

        Raises:
            GTPoseAccessError: the method does not declare ``uses_gt_poses``.
        """
        self._check_poses()
        return self._f.rotations_at(np.asarray(t_us))


# ----------------------------------------------------------------------------------------------------------
class Method(Plugin):
    """Base class of reconstruction methods (registry group ``methods``).

    The plugin protocol (:class:`panoscan.plugins.Plugin`, docs/PLUGINS.md) plus the method's hooks. Subclasses set the class attributes and implement :meth:`reconstruct`. Optional hooks: :meth:`setup`
    (load weights, compile; timed apart from the reconstruction) and :meth:`teardown`.

    Attributes:
        name: the registry name.
        requires: extras the method needs (``("torch",)``); checked before it runs.
        uses_gt_poses: True when the method reads the ground-truth trajectory.
        Config: a frozen dataclass of the method's parameters.
        version: bumped when the method's output changes (part of the rerun key).
    """

    name: ClassVar[str] = ""
    requires: ClassVar[tuple[str, ...]] = ()
    uses_gt_poses: ClassVar[bool] = False
    Config: ClassVar[type] = EmptyConfig
    version: ClassVar[str] = "1"
    #: The Config field that names a weight file, when the Config has it: the file's sha256, not the value,
    #: enters the run key, and results and the leaderboard show its short hash and training dataset.
    checkpoint_field: ClassVar[str] = "checkpoint"
    #: ``"fast"`` (a quick-preset scene in about a minute here) or ``"slow"`` (minutes a scene): ``make demo``
    #: benches the fast methods and prints the command that ranks the slow ones too.
    cost: ClassVar[str] = "fast"

    def __init__(self, config: Any = None) -> None:
        cfg_cls = type(self).Config
        if not (dataclasses.is_dataclass(cfg_cls) and isinstance(cfg_cls, type)):
            raise PanoScanError(f"{type(self).__name__}.Config must be a dataclass, got {cfg_cls!r}")
        if config is None:
            config = cfg_cls()
        elif isinstance(config, dict):
            config = from_dict(cfg_cls, config)
        elif not isinstance(config, cfg_cls):
            raise PanoScanError(
                f"{self.display_name} config must be a {cfg_cls.__name__}, a dict or None, got {type(config).__name__}")
        self.config = config
        self.stage_timings: dict[str, float] = {}

    @property
    def display_name(self) -> str:
        """The registry name, or the class name when unset."""
        return self.name or type(self).__name__

    def stage(self, name: str) -> contextlib.AbstractContextManager[None]:
        """Time a named stage: ``with self.stage("map"): ...`` (seconds end up in the result file)."""
        return timer(name, self.stage_timings)

    def describe(self) -> dict[str, Any]:
        """JSON-able identity of the method and its configuration (stored in every result).

        When :meth:`checkpoint_file` names a file, ``checkpoint`` (its identity:
        :func:`benchmark.training.checkpoints.checkpoint_identity`) and ``checkpoint_sha256`` are added.
        """
        out = {"name": self.display_name, "class": f"{type(self).__module__}:{type(self).__qualname__}",
               "version": str(self.version), "requires": list(self.requires),
               "uses_gt_poses": bool(self.uses_gt_poses), "config": to_dict(self.config)}
        path = self.checkpoint_file()
        if path is not None:
            from benchmark.training.checkpoints import checkpoint_identity

            ident = checkpoint_identity(path, self.checkpoint_field)
            out.update(checkpoint=ident, checkpoint_sha256=ident["sha256"])
        return out

    def checkpoint_file(self) -> Path | None:
        """The weight file the Config's :attr:`checkpoint_field` names; None without such a field or file.

        The default reads the value as a path (``~`` expanded). A method whose values name files
        indirectly (``builtin:NAME``, "" for a committed default) overrides this to resolve them; a value
        that names no file gives None here (the method's :meth:`setup` reports it).
        """
        value = getattr(self.config, self.checkpoint_field, None) if self.checkpoint_field else None
        if not isinstance(value, str) or not value:
            return None
        path = Path(value).expanduser()
        return path if path.is_file() else None

    def setup(self) -> None:
        """Optional: one-off preparation before :meth:`reconstruct` (not part of the end-to-end time)."""

    def teardown(self) -> None:
        """Optional: release resources after the scene."""

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Reconstruct the panorama of one scene."""
        raise NotImplementedError(f"{type(self).__name__} does not implement reconstruct()")
