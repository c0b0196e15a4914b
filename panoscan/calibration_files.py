"""Camera calibration files -> :class:`panoscan.geometry.Camera` (pure core).

Formats (``CALIBRATION_FORMATS``), recognised by content:

- ``ecd``: the Event Camera Dataset's ``calib.txt``: ``fx fy cx cy [k1 k2 p1 p2 [k3]]`` (radial-tangential,
  OpenCV order) on one or more lines. It holds no sensor size: the caller gives width and height.
- ``ros``: a ROS ``camera_info`` YAML (``image_width``, ``image_height``, ``camera_matrix.data`` 3x3 row-major,
  ``distortion_model`` ``plumb_bob`` (k1 k2 p1 p2 k3) / ``equidistant`` or ``fisheye`` (k1..k4) / ``none``,
  ``distortion_coefficients.data``), as ECRot's ``calib/*.yaml`` and camera_calibration write it.
- ``kalibr``: a Kalibr camchain YAML (``cam0:`` ... with ``camera_model: pinhole``, ``intrinsics [fu fv pu
  pv]``, ``distortion_model`` ``radtan`` (k1 k2 r1 r2 = k1 k2 p1 p2) / ``equidistant`` (k1..k4) / ``none``,
  ``resolution [w h]``); ``camera`` picks the entry (default the first, ``cam0``).
- ``json``: a PanoScan ``Camera.to_dict()``.

Kalibr and ROS use OpenCV's camera axes and pixel convention (pixel centres at integer coordinates), as
PanoScan does, so intrinsics are taken as they are. A size given by the caller must match the file's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name
from panoscan.geometry.camera import Camera

__all__ = ["CALIBRATION_FORMATS", "detect_calibration_format", "read_calibration_file"]

#: Formats :func:`read_calibration_file` reads.
CALIBRATION_FORMATS: tuple[str, ...] = ("ecd", "ros", "kalibr", "json")
_ROS_MODELS = {"plumb_bob": "radtan", "radtan": "radtan", "rational_polynomial": None, "equidistant": "equidistant",
               "fisheye": "equidistant", "none": "none", "": "none"}
_KALIBR_MODELS = {"radtan": "radtan", "equidistant": "equidistant", "none": "none"}


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _load_yaml(p: Path) -> Any:
    try:
        import yaml
    except ImportError:  # pragma: no cover - a declared dependency
        raise PanoScanError(f"{p}: reading YAML calibration needs PyYAML (pip install pyyaml)") from None
    text = p.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML:1.0"):
        raise PanoScanError(f"{p}: an OpenCV FileStorage YAML (%YAML:1.0) is not supported; write the intrinsics as a "
                            "ROS camera_info YAML, a Kalibr camchain or a Camera JSON")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise PanoScanError(f"{p}: not readable YAML ({_one_line(exc)})") from None


def detect_calibration_format(path: str | os.PathLike[str]) -> str:
    """One of :data:`CALIBRATION_FORMATS` by content.

    Raises:
        PanoScanError: no such file, or none of the formats.
    """
    p = Path(path)
    if not p.is_file():
        raise PanoScanError(f"{p}: no such calibration file")
    head = p.read_bytes()[:4096].decode("utf-8", "replace").lstrip()
    if head.startswith("{"):
        return "json"
    if p.suffix.lower() in (".yaml", ".yml") or ":" in head.split("\n", 1)[0]:
        d = _load_yaml(p)
        if isinstance(d, dict):
            if "camera_matrix" in d or "image_width" in d:
                return "ros"
            if any(isinstance(v, dict) and "intrinsics" in v for v in d.values()):
                return "kalibr"
        raise PanoScanError(f"{p}: a YAML file that is neither a ROS camera_info (camera_matrix, image_width) nor a "
                            "Kalibr camchain (cam0: intrinsics, resolution)")
    return "ecd"


def _text_numbers(p: Path) -> list[float]:
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PanoScanError(f"{p}: cannot read the calibration ({_one_line(exc)})") from None
    vals: list[float] = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").strip()
        if not s:
            continue
        try:
            vals += [float(tok) for tok in s.split()]
        except ValueError:
            raise PanoScanError(f"{p}: line {no}: not numbers: {line.strip()[:60]!r}") from None
    return vals


def _check_size(p: Path, got: tuple[int, int], width: int | None, height: int | None) -> tuple[int, int]:
    if width is not None and height is not None and (int(width), int(height)) != got:
        raise PanoScanError(f"{p}: calibration is for {got[0]} x {got[1]}, the sensor is {width} x {height}")
    return got


def _camera(p: Path, w: int, h: int, fx: float, fy: float, cx: float, cy: float, model: str,
            coeffs: list[float]) -> Camera:
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if model == "none" and any(coeffs):
        raise PanoScanError(f"{p}: distortion model none with non-zero coefficients {coeffs}")
    try:
        return Camera(int(w), int(h), K, model, tuple(coeffs) if model != "none" else ())
    except PanoScanError as exc:
        raise PanoScanError(f"{p}: {exc}") from None


def read_calibration_file(path: str | os.PathLike[str], *, width: int | None = None, height: int | None = None,
                          format: str = "auto", camera: str | None = None) -> Camera:
    """The camera a calibration file describes (module docstring).

    Args:
        path: the file.
        width: sensor columns (required for ``ecd``; checked against the file otherwise).
        height: sensor rows (likewise).
        format: ``"auto"`` or one of :data:`CALIBRATION_FORMATS`.
        camera: the Kalibr entry (``cam0``, ``cam1``, ...); default the first.

    Raises:
        PanoScanError: unreadable, an unsupported model (named, with the supported ones), missing fields,
            a size that differs from the given one, or invalid intrinsics.
    """
    p = Path(path)
    fmt = detect_calibration_format(p) if format == "auto" else format
    if fmt not in CALIBRATION_FORMATS:
        raise unknown_name("calibration format", fmt, ["auto", *CALIBRATION_FORMATS])
    if not p.is_file():
        raise PanoScanError(f"{p}: no such calibration file")
    if fmt in ("ecd", "json"):
        if fmt == "ecd" and (width is None or height is None):
            raise PanoScanError(f"{p}: an `fx fy cx cy [k1 k2 p1 p2 [k3]]` file holds no sensor size; give the sensor "
                                "(--sensor NAME or --size WxH)")
        if fmt == "json":
            try:
                d = json.loads(p.read_text())
            except (OSError, ValueError) as exc:
                raise PanoScanError(f"{p}: not readable JSON ({_one_line(exc)})") from None
            if not isinstance(d, dict) or "K" not in d:
                raise PanoScanError(f"{p}: expected a Camera JSON object (width, height, K, distortion, dist_coeffs)")
            w = int(d.get("width", width if width is not None else 0))
            h = int(d.get("height", height if height is not None else 0))
            _check_size(p, (w, h), width, height)
            try:
                return Camera.from_dict({**d, "width": w, "height": h})
            except (PanoScanError, TypeError, ValueError) as exc:
                raise PanoScanError(f"{p}: not a valid camera ({_one_line(exc)})") from None
        vals = _text_numbers(p)
        if len(vals) not in (4, 8, 9):
            raise PanoScanError(f"{p}: {len(vals)} numbers; expected fx fy cx cy [k1 k2 p1 p2 [k3]] (4, 8 or 9)")
        coeffs = vals[4:]
        return _camera(p, int(width), int(height), *vals[:4], "radtan" if any(coeffs) else "none",
                       coeffs if any(coeffs) else [])
    if fmt == "ros":
        return _ros(p, _load_yaml(p), width, height)
    return _kalibr(p, _load_yaml(p), width, height, camera)


def _ros(p: Path, d: Any, width: int | None, height: int | None) -> Camera:
    if not isinstance(d, dict):
        raise PanoScanError(f"{p}: not a ROS camera_info YAML mapping")
    try:
        w, h = int(d["image_width"]), int(d["image_height"])
        K = np.asarray(d["camera_matrix"]["data"], dtype=np.float64).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise PanoScanError(f"{p}: ROS camera_info needs image_width, image_height and camera_matrix.data (9 "
                            f"numbers) ({type(exc).__name__}: {_one_line(exc)})") from None
    raw_model = str(d.get("distortion_model", "none") or "none").lower()
    if raw_model not in _ROS_MODELS or _ROS_MODELS[raw_model] is None:
        raise PanoScanError(f"{p}: distortion_model {raw_model!r} is not supported (supported: plumb_bob, "
                            "equidistant / fisheye, none)")
    model = _ROS_MODELS[raw_model]
    coeffs = [float(v) for v in ((d.get("distortion_coefficients") or {}).get("data") or [])]
    if model == "radtan":
        coeffs = (coeffs + [0.0] * 5)[:5] if len(coeffs) <= 5 else coeffs
        if len(coeffs) != 5:
            raise PanoScanError(f"{p}: plumb_bob needs 5 coefficients (k1 k2 p1 p2 k3), got {len(coeffs)}")
        if not any(coeffs):
            model, coeffs = "none", []
    elif model == "equidistant" and len(coeffs) != 4:
        raise PanoScanError(f"{p}: {raw_model} needs 4 coefficients (k1 k2 k3 k4), got {len(coeffs)}")
    if K[0, 1] != 0:
        raise PanoScanError(f"{p}: camera_matrix has skew {K[0, 1]}; PanoScan cameras have none")
    _check_size(p, (w, h), width, height)
    return _camera(p, w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], model, coeffs)


def _kalibr(p: Path, d: Any, width: int | None, height: int | None, camera: str | None) -> Camera:
    cams = {k: v for k, v in d.items() if isinstance(v, dict) and "intrinsics" in v} if isinstance(d, dict) else {}
    if not cams:
        raise PanoScanError(f"{p}: no Kalibr camera entries (cam0: camera_model, intrinsics, resolution)")
    name = camera if camera is not None else sorted(cams)[0]
    if name not in cams:
        raise unknown_name(f"camera in {p}", name, sorted(cams))
    c = cams[name]
    cm = str(c.get("camera_model", "pinhole")).lower()
    if cm != "pinhole":
        raise PanoScanError(f"{p}: {name}: camera_model {cm!r} is not supported (supported: pinhole)")
    raw_model = str(c.get("distortion_model", "none")).lower()
    if raw_model not in _KALIBR_MODELS:
        raise PanoScanError(f"{p}: {name}: distortion_model {raw_model!r} is not supported (supported: radtan, "
                            "equidistant, none)")
    model = _KALIBR_MODELS[raw_model]
    try:
        fx, fy, cx, cy = (float(v) for v in c["intrinsics"])
        w, h = (int(v) for v in c["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise PanoScanError(f"{p}: {name}: needs intrinsics [fu, fv, pu, pv] and resolution [w, h] "
                            f"({type(exc).__name__}: {_one_line(exc)})") from None
    coeffs = [float(v) for v in (c.get("distortion_coeffs") or [])]
    need = {"radtan": 4, "equidistant": 4, "none": 0}[model]
    if model != "none" and len(coeffs) != need:
        raise PanoScanError(f"{p}: {name}: {raw_model} needs {need} distortion_coeffs, got {len(coeffs)}")
    _check_size(p, (w, h), width, height)
    return _camera(p, w, h, fx, fy, cx, cy, model, coeffs)
