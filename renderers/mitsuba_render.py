"""The ``mitsuba`` renderer: the panorama as a Mitsuba 3 ``envmap`` emitter seen through a perspective sensor.

It is the reference renderer: every pixel is the Monte-Carlo box average of its footprint (``spp`` rays per
rendered pixel, box reconstruction filter), against which the fast ``remap`` renderer is checked.

Conventions (REFERENCES.md section 4). Mitsuba's camera looks along +z with +y up and image x along -x;
our camera frame is OpenCV's (x right, y down, z forward), so the two differ by F = diag(-1, -1, 1), a
rotation by 180 deg about z. We use Mitsuba world = F * our world; then the sensor's ``to_world`` is
F R F. Mitsuba's envmap maps a direction d to u = atan2(d.x, -d.z) / 2pi, v = acos(d.y) / pi; for
d = F d_ours that is exactly our (phi / 2pi + 0.5, theta / pi + 0.5), so the layouts agree without a roll
or flip. Its lookup puts column j at u = (j + 0.5) / W like ours, but row k at v = k / (rows - 1) (rows
through the poles), so the bitmap handed to Mitsuba has 2H + 1 rows: our rows and the mid-points between
them (the linear interpolation across the pole uses the row on the far side, as in ``remap``): Mitsuba's
bilinear lookup then equals ours exactly.

Lens distortion: an undistorted pinhole image with square pixels and a centred principal point, covering
every ray of the camera at ``supersample`` times its finest pixel density, is rendered and then remapped
(bilinear) through the exact per-pixel bearings of the camera. A camera that already is such a pinhole is
rendered directly. The sensor pose is updated per frame through ``mi.traverse`` (no recompilation).
"""

from __future__ import annotations

import math
import warnings
import weakref
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from panoscan.errors import MissingDependencyError, PanoScanError, unknown_name
from renderers.base import Renderer
from renderers.remap import check_out, check_panorama, check_rotations, pad_level

__all__ = ["MitsubaConfig", "MitsubaRenderer", "mitsuba_envmap_layout", "import_mitsuba"]

_F = np.diag([-1.0, -1.0, 1.0])
_SAMPLERS = ("independent", "stratified", "multijitter", "ldsampler")


def import_mitsuba(variant: str = "llvm_ad_rgb") -> Any:
    """Import Mitsuba 3 with ``variant`` (falls back to ``scalar_rgb`` with a warning).

    Raises:
        MissingDependencyError: Mitsuba is not installed.
    """
    try:
        import mitsuba as mi
    except ImportError as exc:
        raise MissingDependencyError(
            f"the mitsuba renderer needs Mitsuba 3 ({exc}): pip install 'panoscan[mitsuba]'") from exc
    current = None
    try:
        current = mi.variant()
    except Exception:  # no variant set yet
        current = None
    if current == variant:
        return mi
    try:
        mi.set_variant(variant)
    except Exception as exc:  # variant not compiled in, or its JIT backend (LLVM) is missing
        if variant == "scalar_rgb":
            raise PanoScanError(f"Mitsuba variant 'scalar_rgb' is not available: {exc}") from exc
        warnings.warn(f"Mitsuba variant {variant!r} is not available ({exc}); falling back to 'scalar_rgb' "
                      "(10-30x slower; for llvm_ad_rgb install LLVM, e.g. apt-get install libllvm19)",
                      RuntimeWarning, stacklevel=3)
        mi.set_variant("scalar_rgb")
    return mi


def mitsuba_envmap_layout(pano: np.ndarray) -> np.ndarray:
    """Our H x W equirect panorama resampled to the (2H + 1) x W grid Mitsuba's envmap lookup expects.

    Row k of the result lies at latitude theta = (k / 2H - 0.5) pi: even k are the mid-points between our
    rows (k = 0 and 2H: the poles, the mean of row 0 and row 0 at longitude + 180 deg), odd k our rows.
    """
    pano = np.asarray(pano, dtype=np.float32)
    H, W = pano.shape
    padded = pad_level(pano)[:, 1:-1]  # rows -1 .. H (pole-reflected), columns 0 .. W - 1
    out = np.empty((2 * H + 1, W), dtype=np.float32)
    out[1::2] = pano
    out[0::2] = 0.5 * (padded[:-1] + padded[1:])
    return out


@dataclass(frozen=True)
class MitsubaConfig:
    """Configuration of the Mitsuba renderer.

    Attributes:
        spp: samples per rendered pixel (of the virtual pinhole image when the camera needs one).
        variant: Mitsuba variant; ``scalar_rgb`` is the fallback when it is unavailable.
        supersample: density of the virtual pinhole image relative to the camera's finest pixel spacing.
        sampler: Mitsuba sampler plugin.
        seed: base seed; each frame's seed is this mixed with a hash of its rotation (deterministic per
            frame, whatever the batching).
        threads: Dr.Jit worker threads (process-wide setting, applied at render time); 0 leaves it.
        max_virtual_size: largest side of the virtual pinhole image (guards against extreme lenses).
    """

    spp: int = 16
    variant: str = "llvm_ad_rgb"
    supersample: float = 2.0
    sampler: str = "independent"
    seed: int = 0
    threads: int = 0
    max_virtual_size: int = 8192


class _Virtual:
    """The pinhole image actually rendered, and the maps from it to the camera's pixels (or none)."""

    def __init__(self, camera: Any, supersample: float, max_size: int) -> None:
        w, h = camera.width, camera.height
        K = camera.K
        exact = (camera.distortion == "none" and K[0, 1] == 0.0 and abs(K[0, 0] - K[1, 1]) < 1e-9 * K[0, 0]
                 and abs(K[0, 2] - (w - 1) / 2) < 1e-9 and abs(K[1, 2] - (h - 1) / 2) < 1e-9)
        if exact:
            self.width, self.height, self.f = w, h, float(K[0, 0])
            self.map_x = self.map_y = None
            return
        b = np.asarray(camera.bearings(), dtype=np.float64)
        if b[..., 2].min() < 0.05:
            raise PanoScanError(f"the mitsuba renderer needs every camera ray within ~87 deg of the axis "
                                f"(min bearing z = {b[..., 2].min():.3f}); use the remap renderer")
        xn = b[..., 0] / b[..., 2]
        yn = b[..., 1] / b[..., 2]
        steps = []
        if w > 1:
            steps.append(np.hypot(np.diff(xn, axis=1), np.diff(yn, axis=1)).min())
        if h > 1:
            steps.append(np.hypot(np.diff(xn, axis=0), np.diff(yn, axis=0)).min())
        step = min(steps) if steps else 1.0 / float(K[0, 0])
        f = float(supersample) / step
        half_w = np.abs(xn).max() * f + 2.0
        half_h = np.abs(yn).max() * f + 2.0
        W, H = 2 * math.ceil(half_w), 2 * math.ceil(half_h)
        if max(W, H) > max_size:
            scale = max_size / max(W, H)
            f *= scale
            W, H = 2 * math.ceil(np.abs(xn).max() * f + 2.0), 2 * math.ceil(np.abs(yn).max() * f + 2.0)
        self.width, self.height, self.f = int(W), int(H), f
        self.map_x = (f * xn + (W - 1) / 2).astype(np.float32)
        self.map_y = (f * yn + (H - 1) / 2).astype(np.float32)

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.f))


class MitsubaRenderer(Renderer):
    """Reference renderer: Mitsuba 3 envmap + perspective sensor (registry ``renderers`` / ``mitsuba``).

    ``MitsubaRenderer(config)`` or ``MitsubaRenderer(**config_fields)``. Mitsuba is imported on first
    render. Scenes are cached per (panorama identity, camera); do not modify a panorama in place between
    calls.
    """

    name = "mitsuba"
    requires: tuple[str, ...] = ("mitsuba",)
    Config = MitsubaConfig

    def __init__(self, config: MitsubaConfig | None = None, **kwargs: Any) -> None:
        if kwargs:
            from panoscan.config import apply_overrides

            config = apply_overrides(config or MitsubaConfig(), kwargs)
        cfg = config or MitsubaConfig()
        if cfg.spp < 1:
            raise PanoScanError(f"mitsuba spp must be >= 1, got {cfg.spp}")
        if not cfg.supersample > 0:
            raise PanoScanError(f"mitsuba supersample must be > 0, got {cfg.supersample}")
        if cfg.sampler not in _SAMPLERS:
            raise unknown_name("mitsuba sampler", cfg.sampler, _SAMPLERS)
        if cfg.threads < 0:
            raise PanoScanError(f"mitsuba threads must be >= 0, got {cfg.threads}")
        self.config = cfg
        self._scenes: dict[tuple[Any, ...], tuple[Any, Any, Any, _Virtual]] = {}

    def _scene(self, source: Any, pano: np.ndarray, camera: Any) -> tuple[Any, Any, _Virtual]:
        mi = import_mitsuba(self.config.variant)
        h, w = pano.shape
        sub = pano[:: max(1, h // 16), :: max(1, w // 32)]
        fp = zlib.crc32(np.ascontiguousarray(sub).tobytes()) ^ (h << 16) ^ w
        key = (id(source), fp, camera, mi.variant())
        hit = self._scenes.get(key)
        if hit is not None and hit[0]() is source:
            return hit[1], hit[2], hit[3]
        virtual = _Virtual(camera, self.config.supersample, self.config.max_virtual_size)
        layout = mitsuba_envmap_layout(pano)
        bitmap = mi.Bitmap(np.ascontiguousarray(np.repeat(layout[..., None], 3, axis=2)))
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "direct"},
            "emitter": {"type": "envmap", "bitmap": bitmap},
            "sensor": {
                "type": "perspective",
                "fov": virtual.fov_x_deg,
                "fov_axis": "x",
                "film": {"type": "hdrfilm", "width": virtual.width, "height": virtual.height,
                         "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                "sampler": {"type": self.config.sampler, "sample_count": int(self.config.spp)},
            },
        })
        params = mi.traverse(scene)
        try:
            ref = weakref.ref(source)
        except TypeError:
            ref = (lambda obj: (lambda: obj))(source)
        if len(self._scenes) >= 2:
            self._scenes.pop(next(iter(self._scenes)))
        self._scenes[key] = (ref, scene, params, virtual)
        return scene, params, virtual

    def render(self, panorama: np.ndarray, camera: Any, rotations: np.ndarray, out: np.ndarray | None = None
               ) -> np.ndarray:
        """Render one frame per rotation.

        Args:
            panorama: H x W (W = 2H) float32 linear luminance (docs/FORMAT.md equirectangular mapping).
            camera: a :class:`panoscan.geometry.Camera`.
            rotations: ``[T, 3, 3]`` camera-to-world rotations.
            out: optional ``[T, h, w]`` C-contiguous float32 array to fill and return.

        Returns:
            ``[T, h, w]`` float32 linear luminance frames (``out`` when given).

        Raises:
            MissingDependencyError: Mitsuba is not installed.
            PanoScanError: bad panorama, rotations or ``out``, or a lens too wide for a pinhole image.
        """
        pano = check_panorama(panorama)
        R = check_rotations(rotations)
        shape = (len(R), camera.height, camera.width)
        out = np.empty(shape, dtype=np.float32) if out is None else check_out(out, shape)
        if len(R) == 0:
            return out
        source = panorama if pano is panorama else getattr(panorama, "luminance", panorama)
        scene, params, virtual = self._scene(source, pano, camera)
        mi = import_mitsuba(self.config.variant)
        if self.config.threads:
            import drjit as dr

            if dr.thread_count() != int(self.config.threads):
                dr.set_thread_count(int(self.config.threads))
        if virtual.map_x is not None:
            import cv2
        for i, Ri in enumerate(R):
            M = np.eye(4)
            M[:3, :3] = _F @ Ri @ _F
            params["sensor.to_world"] = mi.ScalarTransform4f(M.tolist())
            params.update()
            seed = (zlib.crc32(Ri.tobytes()) ^ (int(self.config.seed) * 0x9E3779B1)) & 0x7FFFFFFF
            img = np.asarray(mi.render(scene, spp=int(self.config.spp), seed=seed), dtype=np.float32)
            lum = img[..., 0] if img.ndim == 3 else img  # R = G = B: the bitmap holds luminance
            if virtual.map_x is None:
                out[i] = lum
            else:
                out[i] = cv2.remap(np.ascontiguousarray(lum), virtual.map_x, virtual.map_y, cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
        return out
