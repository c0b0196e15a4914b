"""Events from a video, a folder of images or a frame stack (``panoscan simulate``).

The inputs, the pixel conversion (sRGB uint8, linear uint16 and float, Rec.709 luminance) and the outputs
(a scene-format file with ``content = "events"``, or ``t x y p`` text) are described in the command's help
(:mod:`panoscan.cli.simulate`). The output is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.config import apply_overrides
from panoscan.errors import MissingDependencyError, PanoScanError
from panoscan.format import SceneWriter, file_sha256
from panoscan.geometry import Camera
from simulator import EventSimulator, SimulatorConfig

__all__ = ["simulate_input", "NOMINAL_HFOV_DEG", "OUT_KINDS"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".pgm", ".ppm", ".webp")
_REC709 = np.array([0.2126, 0.7152, 0.0722])
#: Horizontal field of view of the nominal pinhole written when the input has no calibration.
NOMINAL_HFOV_DEG = 60.0
_HDF5, _TEXT = "scene file", "text, one t x y p line per event"
#: Output suffix -> what is written.
OUT_KINDS = {".h5": _HDF5, ".hdf5": _HDF5, ".txt": _TEXT}
#: Largest relative difference of aspect ratio --sensor resizes across (more would stretch the image).
_ASPECT_TOL = 0.01


# ------------------------------------------------------------------------------------------- input
def _to_luminance(a: np.ndarray, rgb_order: str, where: str) -> np.ndarray:
    """One frame or stack (..., H, W[, C]) of any supported dtype -> float32 linear luminance."""
    if a.dtype == np.uint8:
        v = a.astype(np.float32) / 255.0
        lin = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)
    elif a.dtype == np.uint16:
        lin = a.astype(np.float32) / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        lin = a.astype(np.float32, copy=False)
    else:
        raise PanoScanError(f"{where}: unsupported pixel type {a.dtype} (expected uint8, uint16 or float)")
    if lin.ndim >= 3 and lin.shape[-1] in (3, 4) and rgb_order:
        w = _REC709 if rgb_order == "rgb" else _REC709[::-1]
        lin = (lin[..., :3] @ w.astype(np.float32)).astype(np.float32)
    return lin


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:  # pragma: no cover - cv2 is a core dependency
        raise MissingDependencyError("reading videos and images needs OpenCV: "
                                     "pip install opencv-python-headless") from None
    return cv2


def _video(path: Path) -> tuple[Iterator[np.ndarray], int | None, float | None]:
    cv2 = _cv2()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise PanoScanError(f"{path}: not a video OpenCV can read")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or None

    def gen() -> Iterator[np.ndarray]:
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield _to_luminance(img, "bgr" if img.ndim == 3 else "", str(path))
        finally:
            cap.release()

    return gen(), n, fps


def _image_files(path: Path) -> list[Path]:
    """The images of a folder input, in the order they become frames."""
    return sorted(f for f in path.iterdir() if f.suffix.lower() in _IMAGE_EXT)


def _folder(path: Path) -> tuple[Iterator[np.ndarray], int, None]:
    files = _image_files(path)
    if not files:
        raise PanoScanError(f"{path}: no images ({', '.join(_IMAGE_EXT)}) in this folder")
    cv2 = _cv2()
    if any(f.suffix.lower() == ".exr" for f in files):
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

    def gen() -> Iterator[np.ndarray]:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise PanoScanError(f"{f}: not an image OpenCV can read")
            yield _to_luminance(img, "bgr" if img.ndim == 3 else "", str(f))

    return gen(), len(files), None


def _stack(path: Path) -> tuple[Iterator[np.ndarray], int, None]:
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path) as z:
                keys = list(z.keys())
                key = "frames" if "frames" in keys else (keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise PanoScanError(f"{path}: holds {len(keys)} arrays ({', '.join(keys)}); "
                                        f"name the frames 'frames'")
                arr = z[key]
        else:
            arr = np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise PanoScanError(f"{path}: not a readable .npy/.npz file ({exc})") from None
    if arr.ndim not in (3, 4) or (arr.ndim == 4 and arr.shape[-1] not in (3, 4)):
        raise PanoScanError(f"{path}: expected frames T x H x W or T x H x W x 3, got shape {arr.shape}")
    if arr.shape[0] < 2:
        raise PanoScanError(f"{path}: need at least 2 frames, got {arr.shape[0]}")

    def gen() -> Iterator[np.ndarray]:
        for k in range(arr.shape[0]):
            yield _to_luminance(np.asarray(arr[k]), "rgb", str(path))

    return gen(), int(arr.shape[0]), None


def _open_input(path: Path) -> tuple[Iterator[np.ndarray], int | None, float | None]:
    if not path.exists():
        raise PanoScanError(f"{path}: no such file or folder")
    if path.is_dir():
        return _folder(path)
    if path.suffix.lower() in (".npy", ".npz"):
        return _stack(path)
    return _video(path)


def _read_timestamps(path: Path) -> np.ndarray:
    try:
        t = np.load(path) if path.suffix.lower() == ".npy" else np.loadtxt(path, ndmin=1)
    except (OSError, ValueError) as exc:
        raise PanoScanError(f"{path}: cannot read timestamps ({exc})") from None
    t = np.asarray(t).reshape(-1)
    if t.size == 0 or not np.all(np.isfinite(t)) or not np.all(t == np.round(t)):
        raise PanoScanError(f"{path}: timestamps must be integer microseconds, one per frame")
    return t.astype(np.int64)


# ------------------------------------------------------------------------------------------- output
class _TextOut:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.partial = path.with_name(path.name + ".partial")
        self._f = open(self.partial, "w")  # noqa: SIM115 - closed in close()/abort()

    def write_events(self, ev: np.ndarray) -> None:
        if len(ev):
            cols = np.stack([ev["t"], ev["x"].astype(np.int64), ev["y"].astype(np.int64),
                             ev["p"].astype(np.int64)], axis=1)
            np.savetxt(self._f, cols, fmt="%d")

    def close(self) -> Path:
        self._f.close()
        os.replace(self.partial, self.path)
        return self.path

    def abort(self) -> None:
        self._f.close()
        self.partial.unlink(missing_ok=True)


def _check_aspect(w: int, h: int, size: tuple[int, int], sensor: str, src: Path) -> None:
    """Refuse resizing ``w x h`` frames to ``size`` when that would stretch them."""
    a, b = w / h, size[0] / size[1]
    if abs(a / b - 1.0) > _ASPECT_TOL:
        raise PanoScanError(f"{src}: frames are {w} x {h} (aspect {a:.3f}), sensor {sensor} is {size[0]} x "
                            f"{size[1]} (aspect {b:.3f}): resizing would stretch them; crop the input to the "
                            "sensor's aspect ratio, or leave out --sensor to simulate at the input's size")


def _input_sha256(src: Path) -> str:
    """sha256 of the input: the file's bytes, or, for a folder, of its images' names and digests (in order)."""
    if not src.is_dir():
        return file_sha256(src)
    h = hashlib.sha256()
    for f in _image_files(src):
        h.update(f.name.encode() + b"\0" + file_sha256(f).encode() + b"\n")
    return h.hexdigest()


def _output_kind(out: Path, force: bool, chunk: int) -> str:
    """What ``out`` becomes (its suffix); raises for an unknown suffix, an existing file or a bad chunk."""
    kind = OUT_KINDS.get(out.suffix.lower())
    if kind is None:
        raise PanoScanError(f"{out}: unknown output type {out.suffix or '(no suffix)'!r}; use one of "
                            f"{', '.join(sorted(OUT_KINDS))} ({'; '.join(sorted(set(OUT_KINDS.values())))})")
    if out.exists() and not force:
        raise PanoScanError(f"{out}: exists (use --force to replace it)")
    if not out.parent.is_dir():
        raise PanoScanError(f"{out}: folder {out.parent} does not exist")
    if chunk < 1:
        raise PanoScanError(f"--chunk must be >= 1, got {chunk}")
    return kind


def _frame_times(src: Path, timestamps: str | None, fps: float | None, video_fps: float | None,
                 n_frames: int | None) -> tuple[np.ndarray | None, float | None]:
    """(the given frame times, or None) and the frame rate to use without them."""
    if timestamps:
        times = _read_timestamps(Path(timestamps))
        if n_frames is not None and times.size != n_frames:
            raise PanoScanError(f"{timestamps}: {times.size} timestamps for {n_frames} frames")
        return times, None
    fps = fps if fps is not None else video_fps
    if fps is None:
        raise PanoScanError(f"{src}: give the frame times with --fps F or --timestamps FILE")
    if not (fps > 0 and np.isfinite(fps)):
        raise PanoScanError(f"--fps must be a positive number, got {fps}")
    return None, fps


def _sensor_camera(sensor: str) -> Camera:
    """A preset name, or ``file:PATH``: a calibration file stating its size (ROS / Kalibr YAML, Camera JSON)."""
    if sensor.startswith("file:"):
        from panoscan.calibration_files import read_calibration_file

        return read_calibration_file(sensor[5:])
    return Camera.preset(sensor)


def _calibration(cam: Camera | None, resized: bool, width: int, height: int, sensor: str | None
                 ) -> tuple[Camera, str]:
    """The camera an events file records and a sentence saying where it comes from."""
    if cam is not None and not resized:
        what = f"calibration {sensor}" if str(sensor).startswith("file:") else f"preset {sensor}"
        return cam, f"{what} (the frames have its size: taken as rendered through its optics)"
    if cam is not None:  # resized frames never went through the preset's lens
        return Camera.pinhole(width, height, NOMINAL_HFOV_DEG), (
            f"nominal pinhole, {NOMINAL_HFOV_DEG:g} deg horizontal FoV, at the size of preset "
            f"{sensor} (the input frames were resized to it, not rendered through its optics)")
    # the input carries no optics: a nominal pinhole, said so in the file
    return Camera.pinhole(width, height, NOMINAL_HFOV_DEG), (
        f"nominal pinhole, {NOMINAL_HFOV_DEG:g} deg horizontal FoV (pass --sensor for a preset)")


def _resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    cv2 = _cv2()
    shrink = frame.shape[1] > size[0] or frame.shape[0] > size[1]
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def simulate_input(src: Path, out: Path, *, preset: str = "noisy", sim_args: Sequence[str] = (),
                   fps: float | None = None, timestamps: str | None = None, sensor: str | None = None,
                   seed: int = 0, chunk: int = 64, force: bool = False, progress: bool = True) -> dict[str, Any]:
    """Simulate the frames of ``src`` and write the events to ``out``; returns what was written.

    Args:
        src: a video, a folder of images, or an ``.npy``/``.npz`` frame stack.
        out: ``.h5``/``.hdf5`` (scene-format events file) or ``.txt`` (``t x y p`` lines).
        preset: the simulator preset (``SimulatorConfig.preset``).
        sim_args: ``key=value`` overrides of the preset's fields.
        fps: the input's frame rate (else the video's own).
        timestamps: a file of frame times in microseconds (instead of ``fps``).
        sensor: a camera preset to resize the frames to (its size; its optics only for frames of its size).
        seed: the simulator seed.
        chunk: frames per simulator call.
        force: replace an existing ``out``.
        progress: show a progress bar on stderr.

    Raises:
        PanoScanError: bad input, options or output path (named).
    """
    from tqdm import tqdm

    src, out = Path(src), Path(out)
    kind = _output_kind(out, force, chunk)
    config = apply_overrides(SimulatorConfig.preset(preset), list(sim_args))
    frames, n_frames, video_fps = _open_input(src)
    times, fps = _frame_times(src, timestamps, fps, video_fps, n_frames)
    cam = _sensor_camera(sensor) if sensor else None
    size = (cam.width, cam.height) if cam is not None else None

    bar = tqdm(total=n_frames, unit="frame", disable=not progress, desc="simulate")
    sim = writer = None
    resized = False
    n_events = 0
    k = 0
    buf: list[np.ndarray] = []
    try:
        def flush() -> None:
            nonlocal n_events
            stack = np.stack(buf)
            idx = np.arange(k - len(stack), k)
            if times is not None:
                if idx[-1] >= times.size:
                    raise PanoScanError(f"{timestamps}: {times.size} timestamps, but the input has more frames")
                t = times[idx]
            else:
                t = np.round(idx * (1e6 / fps)).astype(np.int64)
            try:
                ev = sim.feed(stack, t)
            except PanoScanError as exc:
                raise PanoScanError(f"{src}: frames {int(idx[0])}-{int(idx[-1])}: {exc}") from None
            writer.write_events(ev)
            n_events += len(ev)
            bar.update(len(stack))
            buf.clear()

        for frame in frames:
            if frame.ndim != 2:
                raise PanoScanError(f"{src}: frame {k} has shape {frame.shape}, expected a 2-D image")
            if size is not None and (frame.shape[1], frame.shape[0]) != size:
                if k == 0:
                    _check_aspect(frame.shape[1], frame.shape[0], size, sensor, src)
                resized = True
                frame = _resize(frame, size)
            if sim is None:
                h, w = frame.shape
                sim = EventSimulator(w, h, config, seed=seed)
                writer = SceneWriter(out, width=w, height=h) if kind == _HDF5 else _TextOut(out)
            elif frame.shape != (sim.height, sim.width):
                raise PanoScanError(f"{src}: frame {k} is {frame.shape[1]} x {frame.shape[0]}, the first was "
                                    f"{sim.width} x {sim.height}")
            buf.append(frame)
            k += 1
            if len(buf) >= chunk:
                flush()
        if buf:
            flush()
        if sim is None or k < 2:
            raise PanoScanError(f"{src}: need at least 2 frames, got {k}")
        if times is not None and times.size != k:
            raise PanoScanError(f"{timestamps}: {times.size} timestamps for {k} frames")
        if kind == _HDF5:
            camera, calib = _calibration(cam, resized, sim.width, sim.height, sensor)
            writer.write_calibration(camera)
            writer.set_attrs(scene_id=out.stem, split="none", seed=seed, content="events",
                             source={"kind": "simulate", "id": src.name, "path": str(src),
                                     "sha256": _input_sha256(src)},
                             sensor=sensor or "custom", calibration_source=calib,
                             scan="none", renderer="none",
                             simulator={"preset": preset, "config": config.to_dict()})
        final = writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        bar.close()
    return {"out": str(final), "frames": k, "events": n_events, "width": sim.width, "height": sim.height,
            "preset": preset, "t_last_us": int(sim.t_us or 0)}
