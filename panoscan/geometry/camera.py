"""The event camera's intrinsics and lens distortion (OpenCV camera frame: x right, y down, z forward).

Pixel centres sit at integer coordinates (x = column, y = row); the sensor covers
``[-0.5, width - 0.5) x [-0.5, height - 0.5)``. ``distort``/``undistort`` act on normalised image
coordinates (``K^-1 [x, y, 1]``): undistorted ``xn = (X/Z, Y/Z)`` and distorted ``xd``. Models:

- ``none``: ``xd = xn``.
- ``radtan``: OpenCV's Brown-Conrady model, coefficients ``(k1, k2, p1, p2, k3)``.
- ``equidistant``: OpenCV's fisheye (Kannala-Brandt) model, ``(k1, k2, k3, k4)``:
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, ``xd = theta_d / r * xn``.

``undistort`` inverts ``distort`` by vectorised Newton iterations to 1e-12 (normalised units).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name

__all__ = ["Camera", "DISTORTION_MODELS", "CAMERA_PRESETS"]

DISTORTION_MODELS: dict[str, int] = {"none": 0, "radtan": 5, "equidistant": 4}

_NEWTON_TOL = 1e-12
_NEWTON_MAX_ITER = 50

# name -> (width, height, fx, fy, cx, cy, distortion, coefficients). Sources in Camera.preset's docstring.
_PRESETS: dict[str, tuple[int, int, float, float, float, float, str, tuple[float, ...]]] = {
    "dvxplorer": (640, 480, 548.4, 548.0, 318.6, 242.1, "radtan", (-0.128, 0.072, 2.0e-4, -3.0e-4, 0.0)),
    "davis346": (346, 260, 258.3, 258.1, 172.4, 131.2, "radtan", (-0.335, 0.118, -4.0e-4, -2.0e-4, 0.0)),
    "davis240": (240, 180, 199.092366542, 198.82882047, 132.192071378, 110.712660011, "radtan",
                 (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0)),
    "gen4": (1280, 720, 1052.4, 1052.0, 637.2, 362.5, "equidistant", (-0.042, 0.021, -0.018, 0.005)),
    "dvs128": (128, 128, 138.2, 138.0, 63.8, 64.1, "radtan", (-0.21, 0.05, 0.0, 0.0, 0.0)),
}

CAMERA_PRESETS: tuple[str, ...] = tuple(_PRESETS)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera: sensor size, intrinsic matrix and distortion.

    Attributes:
        width: sensor columns.
        height: sensor rows.
        K: 3 x 3 intrinsic matrix (fx, fy, cx, cy in pixels; skew K[0, 1] allowed). Stored read-only.
        distortion: ``none``, ``radtan`` or ``equidistant``.
        dist_coeffs: the model's coefficients (radtan accepts 4 and pads k3 = 0).
    """

    width: int
    height: int
    K: np.ndarray
    distortion: str = "none"
    dist_coeffs: tuple[float, ...] = ()
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 1 or self.height < 1:
            raise PanoScanError(f"camera width/height must be positive integers, got {self.width} x {self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        K = np.array(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise PanoScanError(f"camera K must be a finite 3 x 3 matrix, got {np.asarray(self.K).tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise PanoScanError(f"camera K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                                f"got {K.tolist()}")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        if self.distortion not in DISTORTION_MODELS:
            raise unknown_name("distortion model", self.distortion, list(DISTORTION_MODELS))
        coeffs = tuple(float(c) for c in self.dist_coeffs)
        need = DISTORTION_MODELS[self.distortion]
        if self.distortion == "radtan" and len(coeffs) == 4:
            coeffs = (*coeffs, 0.0)
        if self.distortion == "none" and coeffs and not any(coeffs):
            coeffs = ()
        if len(coeffs) != need:
            raise PanoScanError(f"distortion {self.distortion!r} needs {need} coefficients, got {len(coeffs)}: "
                                f"{list(coeffs)}")
        if not all(math.isfinite(c) for c in coeffs):
            raise PanoScanError(f"distortion coefficients must be finite, got {list(coeffs)}")
        object.__setattr__(self, "dist_coeffs", coeffs)

    # ----------------------------------------------------------------------------------- construction
    @classmethod
    def preset(cls, name: str) -> Camera:
        """A camera preset with realistic intrinsics.

        - ``dvxplorer`` (640 x 480, 9 um pixels, radtan): representative of published iniVation DVXplorer
          calibrations with a ~5 mm C-mount lens (f ~ 540-555 px, mild barrel distortion, hfov ~ 60 deg);
          the sensor of the paper's real scans. Not one specific unit.
        - ``davis346`` (346 x 260, 18.5 um pixels, radtan): representative of DAVIS346 calibrations with the
          stock ~4.5 mm lens (f ~ 250-260 px, k1 ~ -0.35, hfov ~ 67 deg) as published with public DAVIS346
          recordings (ROS camera_info / Kalibr camchains).
        - ``davis240`` (240 x 180, radtan): the Event Camera Dataset's DAVIS240C calibration (Mueggler et al.,
          IJRR 2017), copied from its ``calib.txt`` (fx fy cx cy k1 k2 p1 p2 k3).
        - ``gen4`` (1280 x 720, 4.86 um pixels, equidistant): representative of Prophesee Gen4 / IMX636
          calibrations in the Kalibr KB4 model with a ~5 mm lens (f ~ 1050 px, as in the TUM-VIE dataset).
        - ``dvs128`` (128 x 128, 40 um pixels, radtan): representative of the DVS128 with its stock lens
          (f ~ 140 px, hfov ~ 50 deg).

        Raises:
            UnknownNameError: ``name`` is not a preset.
        """
        if name not in _PRESETS:
            raise unknown_name("camera preset", name, list(_PRESETS))
        w, h, fx, fy, cx, cy, model, coeffs = _PRESETS[name]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(w, h, K, model, coeffs)

    @staticmethod
    def presets() -> tuple[str, ...]:
        """Names accepted by :meth:`preset`."""
        return CAMERA_PRESETS

    @classmethod
    def pinhole(cls, width: int, height: int, hfov_deg: float) -> Camera:
        """An undistorted camera with square pixels, the given horizontal FoV and a centred principal point."""
        if not 0 < hfov_deg < 180:
            raise PanoScanError(f"pinhole hfov_deg must be in (0, 180), got {hfov_deg}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
        return cls(width, height, K)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (width, height, K as nested lists, distortion, dist_coeffs)."""
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "distortion": self.distortion,
                "dist_coeffs": list(self.dist_coeffs)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        """Inverse of :meth:`to_dict`.

        Raises:
            PanoScanError: a key is missing.
        """
        missing = [k for k in ("width", "height", "K") if k not in d]
        if missing:
            raise PanoScanError(f"camera description lacks {', '.join(missing)} (has: {', '.join(sorted(d))})")
        K = np.asarray(d["K"], dtype=np.float64)
        if K.size == 9:
            K = K.reshape(3, 3)  # HDF5 attributes may hold it flat
        return cls(int(d["width"]), int(d["height"]), K,
                   str(d.get("distortion", "none")), tuple(d.get("dist_coeffs", ())))

    def with_size(self, width: int, height: int) -> Camera:
        """The same lens on a sensor scaled to ``width x height`` (intrinsics scaled about pixel centres)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(width, height, K, self.distortion, self.dist_coeffs)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (self.width, self.height, self.distortion, self.dist_coeffs) == (
            other.width, other.height, other.distortion, other.dist_coeffs) and np.array_equal(self.K, other.K)

    def __hash__(self) -> int:
        return hash((self.width, self.height, self.distortion, self.dist_coeffs, self.K.tobytes()))

    # ------------------------------------------------------------------------------------- properties
    @property
    def fx(self) -> float:
        """Focal length along x (pixels)."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along y (pixels)."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point column."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point row."""
        return float(self.K[1, 2])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view through the principal row, edge to edge, with distortion."""
        b = self.unproject(np.array([[-0.5, self.cy], [self.width - 0.5, self.cy]]))
        return float(np.degrees(np.arctan2(-b[0, 0], b[0, 2]) + np.arctan2(b[1, 0], b[1, 2])))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view through the principal column, edge to edge, with distortion."""
        b = self.unproject(np.array([[self.cx, -0.5], [self.cx, self.height - 0.5]]))
        return float(np.degrees(np.arctan2(-b[0, 1], b[0, 2]) + np.arctan2(b[1, 1], b[1, 2])))

    # ------------------------------------------------------------------------------------- distortion
    def distort(self, xn: np.ndarray) -> np.ndarray:
        """Distorted normalised coordinates ``[..., 2]`` of undistorted ones ``xn [..., 2]``."""
        xn = np.asarray(xn, dtype=np.float64)
        _check_last(xn, 2, "xn")
        if self.distortion == "none":
            return xn.copy()
        x, y = xn[..., 0], xn[..., 1]
        if self.distortion == "radtan":
            k1, k2, p1, p2, k3 = self.dist_coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xy2 = 2.0 * x * y
            xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2
            return np.stack([xd, yd], axis=-1)
        r = np.hypot(x, y)
        th = np.arctan(r)
        scale = np.where(r > 1e-12, _theta_d(th, self.dist_coeffs) / np.where(r > 1e-12, r, 1.0), 1.0)
        return xn * scale[..., None]

    def undistort(self, xd: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates of distorted ones (Newton's method, tolerance 1e-12)."""
        xd = np.asarray(xd, dtype=np.float64)
        _check_last(xd, 2, "xd")
        if self.distortion == "none":
            return xd.copy()
        if self.distortion == "radtan":
            return _undistort_radtan(xd, self.dist_coeffs)
        return _undistort_equidistant(xd, self.dist_coeffs)

    def max_undistorted_radius(self) -> float:
        """Largest normalised radius up to which the radial distortion is monotonic (beyond it, it folds).

        Points beyond it are never reported valid by :meth:`project` (there the model is not invertible).
        """
        if "r_max" not in self._cache:
            self._cache["r_max"] = _monotonic_limit(self)
        return self._cache["r_max"]

    # ------------------------------------------------------------------------------------- projection
    def project(self, d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of camera-frame directions.

        Args:
            d_cam: [..., 3] directions (any length) in the camera frame.

        Returns:
            (px [..., 2] as (x = column, y = row), valid [...] bool): valid when z > 0, inside the lens
            model's invertible range and inside ``[-0.5, w - 0.5) x [-0.5, h - 0.5)``.
        """
        d = np.asarray(d_cam, dtype=np.float64)
        _check_last(d, 3, "d_cam")
        z = d[..., 2]
        front = z > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            zs = np.where(front, z, 1.0)
            xn = d[..., :2] / zs[..., None]
        px = self.normalized_to_pixel(self.distort(xn))
        valid = front & (np.hypot(xn[..., 0], xn[..., 1]) < self.max_undistorted_radius())
        valid &= (px[..., 0] >= -0.5) & (px[..., 0] < self.width - 0.5)
        valid &= (px[..., 1] >= -0.5) & (px[..., 1] < self.height - 0.5)
        return px, valid

    def unproject(self, px: np.ndarray) -> np.ndarray:
        """Unit camera-frame bearings ``[..., 3]`` of pixel coordinates ``[..., 2]`` (lens undistorted)."""
        xn = self.undistort(self.pixel_to_normalized(px))
        d = np.concatenate([xn, np.ones_like(xn[..., :1])], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pixel_to_normalized(self, px: np.ndarray) -> np.ndarray:
        """``K^-1 [x, y, 1]`` (distorted normalised coordinates) of pixel coordinates ``[..., 2]``."""
        px = np.asarray(px, dtype=np.float64)
        _check_last(px, 2, "px")
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        yn = (px[..., 1] - cy) / fy
        xn = (px[..., 0] - cx - s * yn) / fx
        return np.stack([xn, yn], axis=-1)

    def normalized_to_pixel(self, xd: np.ndarray) -> np.ndarray:
        """``K [x, y, 1]`` of distorted normalised coordinates ``[..., 2]``."""
        xd = np.asarray(xd, dtype=np.float64)
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        return np.stack([fx * xd[..., 0] + s * xd[..., 1] + cx, fy * xd[..., 1] + cy], axis=-1)

    def bearings(self) -> np.ndarray:
        """Unit bearings ``(h, w, 3)`` of every pixel centre; computed once per camera, read-only."""
        if "bearings" not in self._cache:
            self._cache["bearings"] = _bearings(self)
        return self._cache["bearings"]

    def undistortion_maps(self, new_K: np.ndarray | None = None, size: tuple[int, int] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps from this camera's image to an undistorted pinhole image.

        Args:
            new_K: intrinsics of the undistorted image (default: this camera's K).
            size: (width, height) of the undistorted image (default: this sensor's).

        Returns:
            (map_x, map_y) float32 ``(height, width)``: the source pixel of every output pixel, for
            ``cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR)``.
        """
        w, h = size if size is not None else (self.width, self.height)
        Kn = np.asarray(new_K if new_K is not None else self.K, dtype=np.float64)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        yn = (ys - Kn[1, 2]) / Kn[1, 1]
        xn = (xs - Kn[0, 2] - Kn[0, 1] * yn) / Kn[0, 0]
        px = self.normalized_to_pixel(self.distort(np.stack([xn, yn], axis=-1)))
        return px[..., 0].astype(np.float32), px[..., 1].astype(np.float32)


# ----------------------------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=8)
def _bearings(cam: Camera) -> np.ndarray:
    """Pixel-centre bearings, shared by equal cameras (a scene reader builds a new Camera per file)."""
    ys, xs = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    b = cam.unproject(np.stack([xs, ys], axis=-1))
    b.setflags(write=False)
    return b


def _check_last(a: np.ndarray, n: int, name: str) -> None:
    if a.shape[-1:] != (n,):
        raise PanoScanError(f"{name} must have a last dimension of {n}, got shape {a.shape}")


def _theta_d(th: np.ndarray, k: tuple[float, ...]) -> np.ndarray:
    t2 = th * th
    return th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _undistort_radtan(xd: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    k1, k2, p1, p2, k3 = coeffs
    tx, ty = xd[..., 0], xd[..., 1]
    x, y = tx.copy(), ty.copy()
    for _ in range(_NEWTON_MAX_ITER):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - tx
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - ty
        if np.all(np.abs(fx) < _NEWTON_TOL) and np.all(np.abs(fy) < _NEWTON_TOL):
            break
        a = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * b
        det = np.where(np.abs(det) < 1e-300, 1e-300, det)
        x = x - (d * fx - b * fy) / det
        y = y - (a * fy - b * fx) / det
    return np.stack([x, y], axis=-1)


def _undistort_equidistant(xd: np.ndarray, k: tuple[float, ...]) -> np.ndarray:
    rd = np.hypot(xd[..., 0], xd[..., 1])
    th = np.minimum(rd, 1.5)
    for _ in range(_NEWTON_MAX_ITER):
        t2 = th * th
        f = _theta_d(th, k) - rd
        if np.all(np.abs(f) < _NEWTON_TOL):
            break
        df = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
        th = np.clip(th - f / np.where(np.abs(df) < 1e-300, 1e-300, df), 0.0, math.pi / 2 - 1e-9)
    big = rd > 1e-12
    scale = np.where(big, np.tan(th) / np.where(big, rd, 1.0), 1.0)
    return xd * scale[..., None]


def _monotonic_limit(cam: Camera) -> float:
    """First undistorted radius where the radial mapping stops increasing (inf if it never does)."""
    if cam.distortion == "none":
        return math.inf
    if cam.distortion == "equidistant":
        th = np.linspace(0.0, math.pi / 2, 20001)
        rd = _theta_d(th, cam.dist_coeffs)
        bad = np.nonzero(np.diff(rd) <= 0)[0]
        return float(np.tan(th[bad[0]])) if bad.size else math.inf
    k1, k2, _, _, k3 = cam.dist_coeffs
    r = np.linspace(0.0, 50.0, 200001)
    r2 = r * r
    rd = r * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
    bad = np.nonzero(np.diff(rd) <= 0)[0]
    return float(r[bad[0]]) if bad.size else math.inf
