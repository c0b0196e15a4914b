"""Real captures: import one event recording as a scene of a capture dataset (``panoscan capture``).

A capture scene file (docs/FORMAT.md, ``content = "capture"``) holds the recording's events, the camera's
calibration and, when an angular velocity is given, a rotation-only trajectory integrated from it; no
ground truth and no simulator attributes. Its root attribute ``trajectory_source`` says what the
trajectory is: ``ground_truth`` false for an IMU-derived estimate (the default), true only when the user
declares it (``trajectory_is_gt``, e.g. a motion-capture or gimbal log).

A capture dataset is a dataset folder (``manifest.json`` of kind ``panoscan-capture``, ``splits/``,
``scenes/``, ``DATASET.md``) that grows one scene at a time; a generated (synthetic) dataset is never
written into. The manifest is read, changed and written under an exclusive lock on ``.capture.lock``,
and scene files are written under a temporary name and renamed when complete (:class:`SceneWriter`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.dataset import SPLITS, load_manifest, write_json_atomic, write_splits, write_text_atomic
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["CaptureConfig", "CaptureInputs", "CaptureResult", "MANIFEST_KIND", "SPLITS",
           "TRAJECTORY_KINDS", "resolve_inputs", "default_scene_id", "default_pano_shape", "capture_attrs", "capture_scene",
           "load_capture_manifest", "capture_card_text"]

#: ``kind`` of a capture dataset's manifest.json.
MANIFEST_KIND = "panoscan-capture"
#: Manifest schema of capture datasets.
MANIFEST_SCHEMA_VERSION = 1
#: ``trajectory_source.kind`` values written by :func:`capture_scene`.
TRAJECTORY_KINDS: tuple[str, ...] = ("imu_constant_angular_velocity", "imu_gyro_integrated", "file", "es-icp")
#: Pose estimators ``poses`` may name: the registry's method whose class offers ``estimate_trajectory``.
POSE_ESTIMATORS: dict[str, str] = {"es-icp": "es-icp-accumulate"}
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_EVENT_NAMES = ("events.txt", "events.h5", "events.hdf5", "events.npy")


@dataclass(frozen=True)
class CaptureConfig:
    """Options of an import (the CLI's defaults live here only).

    Attributes:
        split: the split the scene goes to (``train``, ``val`` or ``test``).
        t_unit: the event file's time unit: ``auto``, ``s`` or ``us``.
        trajectory_rate_hz: sampling rate of the integrated trajectory (>= 1 kHz, docs/FORMAT.md).
        nominal_hfov_deg: horizontal FoV of the nominal pinhole used when neither a calibration file nor a
            sensor preset is given.
        pano_height: panorama rows the benchmark reconstructs (``pano_shape`` = H x 2H); None: matched to
            the sensor's angular resolution at the principal point (pi fx, to a multiple of 64).
        trajectory_is_gt: declare the trajectory ground truth (e.g. from a gimbal or motion capture); an
            IMU-integrated one is an estimate and stays ``ground_truth = false`` by default.
        format: the event file's format (``auto`` or one of ``event_formats.EVENT_FORMATS``).
        order: events out of time order: ``sort`` (stable, within ``reorder_window_us``, reported) or
            ``refuse``.
        reorder_window_us: how late an event may arrive and still be sorted into place (memory holds one
            window of events).
        max_translation_m: a ``trajectory`` file whose camera centre moves more than this is refused.
        poses: estimate the trajectory from the events (``es-icp``), or None.
    """

    split: str = "test"
    t_unit: str = "auto"
    trajectory_rate_hz: float = 1000.0
    nominal_hfov_deg: float = 60.0
    pano_height: int | None = None
    trajectory_is_gt: bool = False
    format: str = "auto"
    order: str = "sort"
    reorder_window_us: int = 100_000
    max_translation_m: float = 0.05
    poses: str | None = None

    def __post_init__(self) -> None:
        from panoscan.pipeline.event_formats import EVENT_FORMATS, ORDER_POLICIES
        from panoscan.pipeline.readers import _check_t_unit

        if self.format != "auto" and self.format not in EVENT_FORMATS:
            raise unknown_name("event format (--format)", self.format, ["auto", *EVENT_FORMATS])
        if self.order not in ORDER_POLICIES:
            raise unknown_name("order policy (--unsorted)", self.order, list(ORDER_POLICIES))
        if int(self.reorder_window_us) < 0:
            raise PanoScanError(f"reorder_window_us must be >= 0, got {self.reorder_window_us}")
        if not self.max_translation_m >= 0:
            raise PanoScanError(f"max_translation_m must be >= 0, got {self.max_translation_m}")
        if self.poses is not None and self.poses not in POSE_ESTIMATORS:
            raise unknown_name("pose estimator (--poses)", self.poses, list(POSE_ESTIMATORS))

        if self.split not in SPLITS:
            raise unknown_name("split", self.split, list(SPLITS))
        _check_t_unit(self.t_unit)
        if not (math.isfinite(self.trajectory_rate_hz) and self.trajectory_rate_hz >= 1000):
            raise PanoScanError(f"trajectory_rate_hz must be >= 1000, got {self.trajectory_rate_hz}")
        if not 0 < self.nominal_hfov_deg < 180:
            raise PanoScanError(f"nominal_hfov_deg must be in (0, 180), got {self.nominal_hfov_deg}")
        if self.pano_height is not None and (isinstance(self.pano_height, bool) or int(self.pano_height) < 8
                                             or int(self.pano_height) != self.pano_height):
            raise PanoScanError(f"pano_height must be an integer >= 8 (or None), got {self.pano_height!r}")


@dataclass(frozen=True)
class CaptureInputs:
    """The files of one import, after resolving an Event Camera Dataset style folder.

    Attributes:
        events: the event file.
        calib: a calibration file, or None.
        angular_velocity: an angular-velocity file, or None.
        found: what was picked from a folder (``{"calib": path, ...}``), reported to the user.
    """

    events: Path
    calib: Path | None = None
    angular_velocity: Path | None = None
    found: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class CaptureResult:
    """What :func:`capture_scene` did."""

    path: Path
    record: dict[str, Any]
    attrs: dict[str, Any]
    manifest_path: Path
    notes: tuple[str, ...] = ()


# ------------------------------------------------------------------------------------------------ inputs
def resolve_inputs(events: str | os.PathLike[str], calib: str | os.PathLike[str] | None = None,
                   angular_velocity: str | os.PathLike[str] | None = None) -> CaptureInputs:
    """The files to import; a folder (the Event Camera Dataset's layout) supplies the ones not given.

    A folder must hold ``events.txt`` (or ``events.h5`` / ``.hdf5`` / ``.npy``); its ``calib.txt`` and
    ``motion.txt`` (one constant angular velocity) are used unless ``calib`` / ``angular_velocity`` are
    given.

    Raises:
        PanoScanError: a path that does not exist, or a folder without an events file.
    """
    ev = Path(events)
    found: dict[str, str] = {}
    cal = Path(calib) if calib is not None else None
    av = Path(angular_velocity) if angular_velocity is not None else None
    if not ev.exists():
        raise PanoScanError(f"{ev}: no such file or folder")
    if ev.is_dir():
        folder = ev
        cands = [folder / n for n in _EVENT_NAMES if (folder / n).is_file()]
        if not cands:
            raise PanoScanError(f"{folder}: a folder without an events file ({', '.join(_EVENT_NAMES)}); give the "
                                "event file itself")
        ev = cands[0]
        found["events"] = str(ev)
        if cal is None and (folder / "calib.txt").is_file():
            cal = folder / "calib.txt"
            found["calib"] = str(cal)
        if av is None and (folder / "motion.txt").is_file():
            av = folder / "motion.txt"
            found["angular_velocity"] = str(av)
    for what, p in (("calibration", cal), ("angular-velocity", av)):
        if p is not None and not p.is_file():
            raise PanoScanError(f"{p}: no such {what} file")
    return CaptureInputs(events=ev, calib=cal, angular_velocity=av, found=found)


def default_scene_id(inputs: CaptureInputs) -> str:
    """The scene id used without ``--id``: the file's stem, or its folder's name for ``events.*`` files."""
    stem = inputs.events.stem
    name = inputs.events.resolve().parent.name if stem == "events" else stem
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip("._-")
    return safe or "capture"


def default_pano_shape(camera: Any, pano_height: int | None = None) -> tuple[int, int]:
    """(H, 2H): ``pano_height``, else the sensor's angular resolution at the principal point (H = pi fx).

    Rounded to a multiple of 64 and clamped to 64..4096 rows.
    """
    if pano_height is not None:
        h = int(pano_height)
    else:
        h = int(round(math.pi * float(camera.fx) / 64.0)) * 64
        h = min(4096, max(64, h))
    return h, 2 * h


def _resolve_camera(rec: Any, *, calib: Path | None, calib_sha: str | None, sensor: str | None,
                    size: tuple[int, int] | None, config: CaptureConfig, where: str) -> tuple[Any, str, str]:
    """(camera, sensor name, calibration_source); ``calib_sha`` is the calibration file's sha256."""
    from panoscan.calibration_files import detect_calibration_format, read_calibration_file
    from panoscan.geometry import Camera

    if sensor is not None and size is not None:
        raise PanoScanError("give the sensor as --sensor NAME or --size WxH, not both")
    preset = Camera.preset(sensor) if sensor is not None else None
    if preset is not None:
        wh = (preset.width, preset.height)
    elif size is not None:
        wh = (int(size[0]), int(size[1]))
    elif rec.size is not None:
        wh = tuple(rec.size)
    elif calib is not None and detect_calibration_format(calib) != "ecd":
        cam = read_calibration_file(calib)  # a YAML / JSON calibration states the sensor size
        wh = (cam.width, cam.height)
    else:
        raise PanoScanError(f"{where}: the sensor size is not in the file; pass --sensor NAME "
                            f"({', '.join(Camera.presets())}) or --size WIDTHxHEIGHT")
    if rec.size is not None and tuple(rec.size) != tuple(wh):
        raise PanoScanError(f"{where}: the file says the sensor is {rec.size[0]} x {rec.size[1]}, but "
                            f"{'--sensor ' + sensor if sensor else '--size'} gives {wh[0]} x {wh[1]}")
    if calib is not None:
        camera = read_calibration_file(calib, width=wh[0], height=wh[1])
        source = f"file {calib} (sha256 {calib_sha})"
    elif preset is not None:
        camera, source = preset, f"preset {sensor}"
    else:
        camera = Camera.pinhole(wh[0], wh[1], config.nominal_hfov_deg)
        source = (f"nominal pinhole, {config.nominal_hfov_deg:g} deg horizontal FoV (no --calib or --sensor: "
                  "the sphere mapping and the reference-free metrics are approximate)")
    return camera, sensor or "custom", source


# ---------------------------------------------------------------------------------------------- dataset
def load_capture_manifest(out_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The capture dataset's manifest, or None for a folder that is new.

    New: it does not exist, is empty, or holds only a capture dataset's own entries (scenes/, splits/,
    the lock) without a manifest yet: another import under way, or one that stopped before writing it.

    Raises:
        PanoScanError: ``out_dir`` is a file, a generated (synthetic) dataset or another non-capture
            folder, or its manifest is not readable JSON.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PanoScanError(f"--out {out} is a file; give a dataset folder (created if missing)")
    man = out / "manifest.json"
    if not man.exists():
        # what a capture dataset holds before its first manifest (another import under way, or one that
        # stopped before writing it) does not make the folder foreign
        ours = (".capture.lock", "scenes", "splits", "DATASET.md")
        others = [p.name for p in out.iterdir() if p.name not in ours] if out.is_dir() else []
        if others:
            raise PanoScanError(f"{out}: exists and is not a capture dataset (no manifest.json; holds "
                                f"{', '.join(sorted(others)[:5])}); give a new or empty folder")
        return None
    manifest = load_manifest(out)
    kind = manifest.get("kind") if isinstance(manifest, dict) else None
    if kind != MANIFEST_KIND:
        what = "a generated (synthetic) dataset" if kind == "panoscan-dataset" else f"a dataset of kind {kind!r}"
        raise PanoScanError(f"{out}: {what}; real captures are not added to it (they would pass for simulated "
                            f"scenes): give another --out for a capture dataset (kind {MANIFEST_KIND!r})")
    if not isinstance(manifest.get("scenes"), dict):
        raise PanoScanError(f"{man}: no 'scenes' record dict; not a capture manifest")
    return manifest


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """An exclusive lock on ``out/.capture.lock`` (POSIX; elsewhere no lock)."""
    out.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(out / ".capture.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def capture_card_text(manifest: dict[str, Any]) -> str:
    """DATASET.md of a capture dataset: what it is and one row per scene."""
    recs = [r for r in manifest.get("scenes", {}).values() if isinstance(r, dict)]
    lines = [f"# {manifest.get('name', 'capture dataset')}: real event captures", "",
             "Real recordings imported with `panoscan capture` (docs/FORMAT.md, content `capture`): events, "
             "calibration and, where an angular velocity was given, a rotation-only trajectory integrated "
             "from it. No ground-truth panorama: methods are scored with reference-free metrics only, and a "
             "trajectory marked `estimate` is not ground truth.", "",
             "| scene | split | events | duration (s) | rate (M ev/s) | sensor | calibration | trajectory | source |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        traj = r.get("trajectory") or "none"
        if r.get("trajectory"):
            traj += " (ground truth)" if r.get("trajectory_ground_truth") else " (estimate)"
        lines.append(f"| {r.get('scene_id')} | {r.get('split')} | {r.get('events', 0):,} | "
                     f"{r.get('duration_us', 0) * 1e-6:.4f} | {r.get('event_rate_hz', 0) / 1e6:.3f} | "
                     f"{r.get('sensor')} {r.get('size', ['?', '?'])[0]}x{r.get('size', ['?', '?'])[1]} | "
                     f"{str(r.get('calibration', '?')).split(' (')[0]} | {traj} | "
                     f"{'/'.join(Path(str((r.get('source') or {}).get('path', '?'))).parts[-2:])} |")
    lines += ["", f"{len(recs)} scene(s); counts per split: "
              + ", ".join(f"{s} {int((manifest.get('counts') or {}).get(s, 0))}" for s in SPLITS), ""]
    return "\n".join(lines)


def _save_dataset(out: Path, manifest: dict[str, Any]) -> Path:
    recs = manifest["scenes"]
    members = {s: [sid for sid, r in recs.items() if r.get("split") == s and r.get("status") == "complete"]
               for s in SPLITS}
    manifest["counts"] = {s: len(ids) for s, ids in members.items()}
    write_splits(out, members)
    path = out / "manifest.json"
    write_json_atomic(path, manifest)
    write_text_atomic(out / "DATASET.md", capture_card_text(manifest))
    return path


# -------------------------------------------------------------------------------------------------- scene
def capture_attrs(*, scene_id: str, split: str, sensor: str, calibration_source: str, source: dict[str, Any],
                  pano_shape: tuple[int, int], t_offset_us: int, command: str | None,
                  trajectory_source: dict[str, Any] | None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The root attributes of a capture scene file (provenance is added by the writer)."""
    attrs: dict[str, Any] = {
        "scene_id": scene_id, "split": split, "content": "capture", "real": True, "sensor": sensor,
        "calibration_source": calibration_source, "source": source, "pano_shape": [int(pano_shape[0]),
                                                                                   int(pano_shape[1])],
        "t_offset_us": int(t_offset_us), "command": command or "",
    }
    if trajectory_source is not None:
        attrs["trajectory_source"] = trajectory_source
    if extra:
        attrs["capture"] = extra
    return attrs


def _one_trajectory_source(inputs: Any, trajectory: str | os.PathLike[str] | None, config: CaptureConfig
                           ) -> tuple[Any, Any]:
    """Drop a folder's motion.txt when another trajectory source is asked for; refuse two sources given.

    Returns:
        The inputs (without the dropped angular velocity) and the dropped file (None when none was).
    """
    dropped_av = None
    if (trajectory is not None or config.poses is not None) and "angular_velocity" in inputs.found:
        dropped_av = inputs.found["angular_velocity"]  # the folder's motion.txt yields to the source asked for
        inputs = dataclasses.replace(inputs, angular_velocity=None,
                                     found={k: v for k, v in inputs.found.items() if k != "angular_velocity"})
    given = [k for k, v in (("--angular-velocity", inputs.angular_velocity), ("--trajectory", trajectory),
                            ("--poses", config.poses)) if v is not None]
    if len(given) > 1:
        raise PanoScanError(f"give one trajectory source, got {' and '.join(given)}")
    if trajectory is not None and not Path(trajectory).is_file():
        raise PanoScanError(f"{trajectory}: no such trajectory file")
    return inputs, dropped_av


def _source_attrs(inputs: Any, src: Any, calib_sha: str | None) -> dict[str, Any]:
    """The scene's ``source`` attribute: the recording's identity, format and decoding (and calibration)."""
    from panoscan.format import file_sha256

    source = {"kind": "real", "id": inputs.events.resolve().parent.name if inputs.events.stem == "events"
              else inputs.events.name, "path": str(inputs.events.resolve()), "sha256": file_sha256(inputs.events),
              "format": src.format, "layout": src.layout, "t_unit": src.t_unit,
              "polarity_encoding": src.polarity_encoding, "decoder": src.decoder}
    if inputs.calib is not None:
        source["calibration"] = {"path": str(inputs.calib.resolve()), "sha256": calib_sha}
    return source


def _stream_notes(st: Any, src: Any, notes: list[str]) -> None:
    """Append to ``notes`` what reading the stream fixed: re-sorted events and events before a time base."""
    if st.resorted:
        notes.append(f"{st.resorted} event(s) were out of time order in the file (stable-sorted; the "
                     f"latest arrived {st.max_lateness_us} us late)")
    skipped = src.header.get("skipped_before_time_base")
    if skipped:
        notes.append(f"{skipped} event(s) before the file's first time word were skipped (no time base)")


def _scene_record(sid: str, config: CaptureConfig, path: Path, st: Any, sensor_name: Any, camera: Any,
                  cal_source: Any, pano: Any, traj_source: Any, source: dict[str, Any], src: Any,
                  added: Any) -> dict[str, Any]:
    """The manifest's record of the written scene: its file, checksum, event statistics and sources."""
    from panoscan.format import file_sha256

    n = st.events
    dur = st.t_last_us
    return {
        "scene_id": sid, "split": config.split, "status": "complete", "file": f"scenes/{path.name}",
        "sha256": file_sha256(path), "bytes": path.stat().st_size, "events": n,
        "positive_fraction": st.positive / n if n else 0.0, "duration_us": dur,
        "event_rate_hz": n / (dur * 1e-6) if dur else 0.0, "sensor": sensor_name,
        "size": [camera.width, camera.height], "calibration": cal_source, "pano_shape": list(pano),
        "trajectory": traj_source["kind"] if traj_source else None,
        "trajectory_ground_truth": bool(traj_source and traj_source["ground_truth"]),
        "source": {"path": source["path"], "sha256": source["sha256"], "format": src.format},
        "added": added,
    }


def _check_scene_id(sid: str) -> None:
    """Refuse a scene id that is not a safe file name (it names ``scenes/<id>.h5``)."""
    if not _SAFE_ID.match(sid):
        raise PanoScanError(f"scene id {sid!r}: use letters, digits, '.', '_' and '-' (starting with a letter or "
                            "digit)")


def _add_scene(out: Path, manifest: dict[str, Any], sid: str, record: dict[str, Any], prov: dict[str, Any],
               command: str | None) -> Path:
    """Put ``record`` in the manifest (replacing the id's old one), note the run, and save the dataset.

    Returns:
        The manifest's path.
    """
    manifest["scenes"].pop(sid, None)
    manifest["scenes"][sid] = record
    manifest["provenance"] = prov
    manifest["runs"].append({"command": command or "", "scene_id": sid, "started": prov["created"]})
    return _save_dataset(out, manifest)


def _scene_attrs(sid: str, config: CaptureConfig, sensor_name: Any, cal_source: Any, source: dict[str, Any],
                 pano: Any, st: Any, command: str | None, traj_source: Any) -> dict[str, Any]:
    """The scene file's attributes (:func:`capture_attrs`), with the import options that shaped it."""
    return capture_attrs(scene_id=sid, split=config.split, sensor=sensor_name,
                         calibration_source=cal_source, source=source, pano_shape=pano,
                         t_offset_us=int(st.t_offset_us or 0), command=command,
                         trajectory_source=traj_source,
                         extra={"events_resorted": st.resorted, "config": {
                             "t_unit": config.t_unit, "format": config.format, "order": config.order,
                             "reorder_window_us": config.reorder_window_us,
                             "trajectory_rate_hz": config.trajectory_rate_hz,
                             "pano_height": config.pano_height}})


def capture_scene(events: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                  calib: str | os.PathLike[str] | None = None, sensor: str | None = None,
                  size: tuple[int, int] | None = None, angular_velocity: str | os.PathLike[str] | None = None,
                  trajectory: str | os.PathLike[str] | None = None, scene_id: str | None = None,
                  config: CaptureConfig | None = None, command: str | None = None,
                  force: bool = False) -> CaptureResult:
    """Import one real recording as ``out_dir/scenes/<scene_id>.h5`` and record it in the dataset.

    The events stream from the file into the scene file in chunks (memory bounded by the chunk and the
    reorder window, whatever the recording's size), so any format of :mod:`panoscan.pipeline.event_formats`
    imports; the scene file is written under a temporary name and renamed when complete, and the manifest
    is only changed after that, so a failure leaves the dataset as it was.

    Args:
        events: an event file (:func:`panoscan.pipeline.event_formats.open_event_file`), or a folder holding
            ``events.txt`` (and maybe ``calib.txt`` and ``motion.txt``, used unless ``calib`` /
            ``angular_velocity``).
        out_dir: the capture dataset folder (created when missing).
        calib: a calibration file (:func:`panoscan.calibration_files.read_calibration_file`: ECD calib.txt,
            ROS camera_info YAML, Kalibr camchain, Camera JSON).
        sensor: a camera preset (its size, and its calibration unless ``calib``).
        size: (width, height) of the sensor (without ``sensor``; then a nominal pinhole unless ``calib``).
        angular_velocity: a file :func:`panoscan.pipeline.readers.read_angular_velocity` reads; gives the
            rotation-only trajectory.
        trajectory: a trajectory file (:func:`panoscan.trajectory_files.read_trajectory_file`: TUM, ECD
            groundtruth.txt, rpg ``sec nsec ...``, HDF5 ``/trajectory``) in the events' original time base;
            stored resampled at ``trajectory_rate_hz``.
        scene_id: the scene's id (default: see :func:`default_scene_id`).
        config: import options.
        command: the command line, recorded in the file and the manifest.
        force: replace a scene of the same id.

    Raises:
        PanoScanError: bad inputs (named), a generated dataset as ``out_dir``, an existing scene id
            without ``force``. Nothing already in the dataset is changed then.
    """
    from panoscan.format import SceneWriter, file_sha256
    from panoscan.pipeline.event_formats import StreamStats, normalise_events, open_event_file
    from panoscan.provenance import provenance

    config = config or CaptureConfig()
    out = Path(out_dir)
    inputs = resolve_inputs(events, calib, angular_velocity)
    inputs, dropped_av = _one_trajectory_source(inputs, trajectory, config)
    sid = scene_id if scene_id is not None else default_scene_id(inputs)
    _check_scene_id(sid)
    load_capture_manifest(out)  # refuse a generated dataset before reading anything
    where = str(inputs.events)
    src = open_event_file(inputs.events, format=config.format, t_unit=config.t_unit)
    calib_sha = file_sha256(inputs.calib) if inputs.calib is not None else None
    camera, sensor_name, cal_source = _resolve_camera(src, calib=inputs.calib, calib_sha=calib_sha, sensor=sensor,
                                                      size=size, config=config, where=where)
    estimator = _pose_estimator(config.poses) if config.poses is not None else None
    pose_file = None
    if trajectory is not None:
        from panoscan.trajectory_files import read_trajectory_file

        pose_file = read_trajectory_file(trajectory, max_translation_m=config.max_translation_m)
    notes: list[str] = [f"picked {k} {v}" for k, v in inputs.found.items() if k != "events"]
    if dropped_av is not None:
        notes.append(f"not used: {dropped_av} (the trajectory comes from "
                     f"{'--trajectory' if trajectory is not None else '--poses ' + str(config.poses)})")
    pano = default_pano_shape(camera, config.pano_height)
    source = _source_attrs(inputs, src, calib_sha)
    st = StreamStats()
    with _locked(out):
        manifest = load_capture_manifest(out)
        scenes_dir = out / "scenes"
        path = scenes_dir / f"{sid}.h5"
        if manifest is not None and sid in manifest["scenes"] and not force:
            raise PanoScanError(f"{out}: already holds scene {sid!r}; give another --id, or --force to replace it")
        if path.exists() and not force:
            raise PanoScanError(f"{path}: exists; give another --id, or --force to replace it")
        scenes_dir.mkdir(parents=True, exist_ok=True)
        kept: list[np.ndarray] = []
        with SceneWriter(path, width=camera.width, height=camera.height) as w:
            for ev in normalise_events(src, size=(camera.width, camera.height), order=config.order,
                                       reorder_window_us=config.reorder_window_us, stats=st):
                w.write_events(ev)
                if estimator is not None:
                    kept.append(ev)
            w.write_calibration(camera)
            traj, traj_source = _trajectory(inputs, pose_file, estimator, kept, camera, st, config, notes)
            kept.clear()
            if traj is not None:
                w.write_trajectory(*traj)
            _stream_notes(st, src, notes)
            attrs = _scene_attrs(sid, config, sensor_name, cal_source, source, pano, st, command, traj_source)
            w.set_attrs(**attrs)
        prov = provenance()
        if manifest is None:
            manifest = {"schema_version": MANIFEST_SCHEMA_VERSION, "kind": MANIFEST_KIND, "name": out.resolve().name,
                        "created": prov["created"], "counts": {}, "provenance": prov, "runs": [], "scenes": {}}
        record = _scene_record(sid, config, path, st, sensor_name, camera, cal_source, pano, traj_source, source,
                               src, prov["created"])
        man_path = _add_scene(out, manifest, sid, record, prov, command)
    return CaptureResult(path=path, record=record, attrs=attrs, manifest_path=man_path, notes=tuple(notes))


def _pose_estimator(name: str) -> Any:
    """The ``estimate_trajectory(events, camera, config)`` of the registry method behind ``name``.

    Reached through :mod:`panoscan.registry` (the pipeline never imports baselines).
    """
    from panoscan import registry

    cls = registry.get("methods", POSE_ESTIMATORS[name])
    fn = getattr(cls, "estimate_trajectory", None)
    if fn is None:
        raise PanoScanError(f"--poses {name}: the registry's method {POSE_ESTIMATORS[name]!r} ({cls.__module__}) "
                            "has no estimate_trajectory front-end")
    return fn


def _trajectory(inputs: CaptureInputs, pose_file: Any, estimator: Any, kept: list[np.ndarray], camera: Any,
                st: Any, config: CaptureConfig, notes: list[str]) -> tuple[Any, dict[str, Any] | None]:
    """(t_us, q) or None, and the ``trajectory_source`` record, from whichever source was given."""
    from panoscan.format import file_sha256
    from panoscan.pipeline.readers import integrate_angular_velocity, read_angular_velocity

    dur = st.t_last_us
    gt = bool(config.trajectory_is_gt)
    if inputs.angular_velocity is not None:
        av = read_angular_velocity(inputs.angular_velocity, t_unit=config.t_unit, t_offset_us=int(st.t_offset_us))
        traj = integrate_angular_velocity(av, dur, rate_hz=config.trajectory_rate_hz)
        kind = TRAJECTORY_KINDS[0] if av.kind == "constant" else TRAJECTORY_KINDS[1]
        ts = {
            "kind": kind, "ground_truth": gt, "rotation_only": True,
            "path": str(inputs.angular_velocity.resolve()), "sha256": file_sha256(inputs.angular_velocity),
            "frame": "camera", "integration": "R(0) = I, R(t + dt) = R(t) exp(omega dt) (body frame)",
            "note": ("declared ground truth by the user" if gt else
                     "an IMU-derived estimate (gyro bias, IMU-camera misalignment and time offset uncorrected), "
                     "not ground truth"),
        }
        if av.kind == "constant":
            ts["angular_velocity_rad_s"] = [float(v) for v in av.omega[0]]
        return traj, ts
    if pose_file is not None:
        from panoscan.geometry import interpolate_quats

        step = max(1, int(1e6 // config.trajectory_rate_hz))
        grid = np.arange(-(-max(dur, 1) // step) + 1, dtype=np.int64) * step
        t_rel = pose_file.t_us - int(st.t_offset_us)
        if t_rel[0] > 0 or t_rel[-1] < dur:
            notes.append(f"the trajectory file covers {t_rel[0] * 1e-6:.6f}..{t_rel[-1] * 1e-6:.6f} s of the events' "
                         f"0..{dur * 1e-6:.6f} s: held constant outside")
        q = interpolate_quats(t_rel, pose_file.q, grid)
        ts = {"kind": "file", "ground_truth": gt, "rotation_only": True, "path": str(pose_file.path.resolve()),
              "sha256": file_sha256(pose_file.path), "format": pose_file.format, "convention": pose_file.convention,
              "translation_m": pose_file.translation_m, "max_translation_m": config.max_translation_m,
              "resampled": f"slerp at {config.trajectory_rate_hz:g} Hz",
              "note": "declared ground truth by the user" if gt else "a recorded trajectory, not declared ground truth"}
        return (grid, q), ts
    if estimator is not None:
        ev = np.concatenate(kept) if kept else np.zeros(0)
        t, q = estimator(ev, camera, None)
        if len(t) >= 2:  # ES-ICP poses come at the event-frame rate: slerp onto the file's >= 1 kHz grid
            from panoscan.trajectory_files import resample_poses

            t, q, _ = resample_poses(np.asarray(t, dtype=np.int64), q, rate_hz=config.trajectory_rate_hz,
                                     start_at_zero=False)
        t = np.asarray(t, dtype=np.int64)
        ts = {"kind": "es-icp", "ground_truth": False, "rotation_only": True,
              "estimator": f"registry methods:{POSE_ESTIMATORS[config.poses]}.estimate_trajectory (default config)",
              "note": "ES-ICP's own estimate (first pose = identity, its own world frame): not ground truth"}
        if config.trajectory_is_gt:
            notes.append("--trajectory-is-gt ignored: an ES-ICP estimate is never ground truth")
        return (t, np.asarray(q, dtype=np.float64)), ts
    return None, None
