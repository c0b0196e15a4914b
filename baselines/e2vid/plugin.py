"""The E2VID+ method plugins: ``e2vid-stitch`` (frames stitched by OpenCV) and ``e2vid-gtpose`` (GT poses).

Both reconstruct frames with the recurrent network (:mod:`baselines.e2vid.frames`) from windows of
``events_per_pixel * w * h`` events (E2VID's 0.35 rule; at most ``max_windows`` windows, growing on scenes
with more events, so the network's cost is bounded), then:

- ``e2vid-stitch`` picks views every ``view_every_s`` seconds after ``warmup_windows`` windows (the network
  needs a few windows to build an image from its zero state), at least ``min_views`` and at most
  ``max_views``, undistorts them to a pinhole image with the calibrated lens, registers them with OpenCV's
  Brown-Lowe pipeline (:mod:`baselines.e2vid.stitch`) and re-renders them into the equirectangular map from
  the stitcher's own cameras (K, R per view). The trajectory is the kept views' rotations relative to the
  first kept view (first pose = identity) at the views' times; the panorama is in that world frame; the mask
  is the pixels the views cover. A stitcher failure raises :class:`~baselines.e2vid.stitch.StitchError`
  naming OpenCV's status. Sensors whose short side is below ``feature_min_px`` (default 64 px, of the network frames: the
  contract test's 64 x 48 sensor) are registered by dense ECC alignment of consecutive views instead
  (``registration="auto"``): feature matching finds nothing there (even noise-free views of the tiny
  test panorama fail with ERR_NEED_MORE_IMGS). Which registration ran is recorded in ``extra``.
- ``e2vid-gtpose`` (``uses_gt_poses = True``) projects every ``frame_stride``-th frame after the warm-up with
  the ground-truth rotation at its time: the network's quality without the stitcher's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import PanoScanError

__all__ = ["E2VIDStitch", "E2VIDGTPose", "E2VIDConfig", "E2VIDStitchConfig", "select_views", "ecc_register"]


@dataclass(frozen=True)
class E2VIDConfig:
    """Frame reconstruction parameters (both variants).

    Attributes:
        checkpoint: weight file: "" = the committed ``cpu`` checkpoint (``baselines/e2vid/weights``); a
            ``.safetensors`` PanoScan checkpoint, or an official E2VID / E2VID+ ``.pth`` / ``.pth.tar``.
        events_per_pixel: events per window per network pixel (E2VID: 0.35).
        max_windows: at most this many windows per scene (0 = no limit).
        bin_factor: integer sensor binning before the network (0 = auto: width // 120, at least 1).
        warmup_windows: windows skipped before views / frames are used (at most a third of the windows).
    """

    checkpoint: str = ""
    events_per_pixel: float = 0.35
    max_windows: int = 160
    bin_factor: int = 0
    warmup_windows: int = 8

    def __post_init__(self) -> None:
        if self.events_per_pixel <= 0:
            raise PanoScanError(f"e2vid: events_per_pixel must be > 0, got {self.events_per_pixel}")
        if self.max_windows < 0 or self.bin_factor < 0 or self.warmup_windows < 0:
            raise PanoScanError(f"e2vid: max_windows, bin_factor and warmup_windows must be >= 0, got "
                                f"{self.max_windows}, {self.bin_factor}, {self.warmup_windows}")


@dataclass(frozen=True)
class E2VIDStitchConfig(E2VIDConfig):
    """Parameters of ``e2vid-stitch`` (frame reconstruction + view choice + registration).

    Attributes:
        view_every_s: one view per this many seconds of the scan.
        min_views, max_views: bounds on the number of views.
        registration: ``auto`` (the stitcher unless the sensor's short side < ``feature_min_px``),
            ``stitcher`` or ``ecc``.
        feature_min_px: the short side below which ``auto`` registers by ECC.
        ecc_model: ``translation`` or ``homography`` (ECC registration).
        matcher: ``range`` (sequential neighbours, linear cost) or ``all`` (cv2.Stitcher PANORAMA, all pairs).
        range_width: views each view is matched with, itself included (``range``).
        min_side: the short side the views are upsampled to before feature detection.
        features: ``orb`` or ``sift`` (``range``).
        conf_thresh: the pair confidence needed to join the panorama.
    """

    view_every_s: float = 0.4
    min_views: int = 4
    max_views: int = 40
    registration: str = "auto"
    feature_min_px: int = 64
    ecc_model: str = "translation"
    matcher: str = "range"
    range_width: int = 4
    min_side: int = 360
    features: str = "orb"
    conf_thresh: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.registration not in ("auto", "stitcher", "ecc"):
            raise PanoScanError(f"e2vid-stitch: registration must be auto, stitcher or ecc, got "
                                f"{self.registration!r}")
        if self.ecc_model not in ("translation", "homography"):
            raise PanoScanError(f"e2vid-stitch: ecc_model must be translation or homography, got {self.ecc_model!r}")
        if self.matcher not in ("range", "all"):
            raise PanoScanError(f"e2vid-stitch: matcher must be 'range' or 'all', got {self.matcher!r}")
        if self.features not in ("orb", "sift"):
            raise PanoScanError(f"e2vid-stitch: features must be 'orb' or 'sift', got {self.features!r}")
        if self.view_every_s <= 0 or self.min_views < 2 or self.max_views < self.min_views:
            raise PanoScanError(f"e2vid-stitch: need view_every_s > 0 and 2 <= min_views <= max_views, got "
                                f"{self.view_every_s}, {self.min_views}, {self.max_views}")


@dataclass(frozen=True)
class E2VIDGTPoseConfig(E2VIDConfig):
    """Parameters of ``e2vid-gtpose``.

    Attributes:
        frame_stride: project every this-many-th frame after the warm-up.
    """

    frame_stride: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.frame_stride < 1:
            raise PanoScanError(f"e2vid-gtpose: frame_stride must be >= 1, got {self.frame_stride}")


def select_views(t_us: np.ndarray, *, first: int, every_us: float, min_views: int, max_views: int) -> np.ndarray:
    """Frame indices of views: one per ``every_us`` from frame ``first`` on, within [min_views, max_views].

    Returns increasing, distinct indices (fewer than ``min_views`` only when there are fewer frames).
    """
    n = len(t_us)
    first = min(int(first), max(0, n - min_views))
    span = float(t_us[-1] - t_us[first]) if n else 0.0
    k = int(np.clip(np.floor(span / every_us) + 1, min_views, max_views))
    targets = np.linspace(float(t_us[first]), float(t_us[-1]), k) if n else np.zeros(0)
    idx = np.unique(np.clip(np.searchsorted(t_us, targets), first, n - 1))
    return idx.astype(np.int64)


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(M)
    R = u @ vt
    if np.linalg.det(R) < 0:
        R = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return R


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def ecc_register(views: list[np.ndarray], K: np.ndarray, *, model: str = "translation",
                 iterations: int = 200) -> np.ndarray:
    """Rotations ``[n, 3, 3]`` (camera to the first view's frame) of pinhole views by dense ECC alignment.

    Consecutive views are aligned by ``cv2.findTransformECC`` (Gaussian-smoothed, 5 px). With
    ``model="homography"``, ``H ~ K R_i^T R_{i-1} K^-1`` for a rotating pinhole camera, so each relative
    rotation is the nearest rotation to ``K^-1 H K``; with ``model="translation"`` (two parameters: the
    robust choice for small, smooth, few-event frames) the image shift t moves the principal ray to
    ``K^-1 (c + t)``, and the relative rotation is the smallest one doing that (no roll).

    Raises:
        StitchError: ECC did not converge on a pair (status ``ECC_FAIL``).
        PanoScanError: an unknown model.
    """
    import cv2

    from baselines.e2vid.stitch import StitchError, to_bgr8

    if model not in ("translation", "homography"):
        raise PanoScanError(f"ecc_register: model must be 'translation' or 'homography', got {model!r}")
    Kinv = np.linalg.inv(K)
    c = np.array([K[0, 2], K[1, 2], 1.0])
    ray = Kinv @ c
    ray /= np.linalg.norm(ray)
    Rs = [np.eye(3)]
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(iterations), 1e-6)
    motion = cv2.MOTION_TRANSLATION if model == "translation" else cv2.MOTION_HOMOGRAPHY
    prev = to_bgr8(views[0])[:, :, 0].astype(np.float32)
    for i in range(1, len(views)):
        cur = to_bgr8(views[i])[:, :, 0].astype(np.float32)
        W = np.eye(2 if model == "translation" else 3, 3, dtype=np.float32)
        try:
            _, W = cv2.findTransformECC(prev, cur, W, motion, crit, None, 5)
        except cv2.error as exc:
            raise StitchError("ECC_FAIL", f"views {i - 1} -> {i}: {str(exc).strip().splitlines()[-1]}") from exc
        if model == "translation":
            moved = Kinv @ (c + np.array([W[0, 2], W[1, 2], 0.0]))
            M = _rotation_between(ray, moved / np.linalg.norm(moved))  # ~ R_i^T R_{i-1}
        else:
            M = Kinv @ W.astype(np.float64) @ K
            M = _nearest_rotation(M / np.cbrt(np.linalg.det(M)))
        Rs.append(Rs[-1] @ M.T)
        prev = cur
    return np.stack(Rs)


def _frames(method: Method, scene: Scene, cfg: E2VIDConfig) -> Any:
    from baselines.e2vid.frames import auto_bin_factor, reconstruct_frames

    cam = scene.camera
    with method.stage("read_events"):
        ev = scene.events()
    f = cfg.bin_factor or auto_bin_factor(cam.width)
    stack = reconstruct_frames(ev, cam, method.model, events_per_pixel=cfg.events_per_pixel,
                               max_windows=cfg.max_windows or None, bin_factor=f,
                               num_bins=method.model.cfg.num_bins,
                               normalise_input=method.model.cfg.normalise_input)
    for k, v in stack.timings.items():
        method.stage_timings[k] = method.stage_timings.get(k, 0.0) + v
    return stack, f


def _warmup(cfg: E2VIDConfig, n_frames: int) -> int:
    """Windows skipped: ``warmup_windows``, but at most a third of a short scene's windows."""
    return min(int(cfg.warmup_windows), n_frames // 3)


class _E2VIDBase(Method):
    requires = ("torch",)
    version = "1"

    @classmethod
    def trainer(cls) -> Any:
        """The training side (``panoscan train e2vid-stitch --config cpu``): one network for both variants."""
        from baselines.e2vid.train import E2VIDTrainer

        return E2VIDTrainer()

    def checkpoint_file(self) -> Path | None:
        """The weight file whose sha256 enters the run key ("" = the committed ``cpu`` checkpoint)."""
        from baselines.e2vid.checkpoint import default_checkpoint

        path = Path(self.config.checkpoint).expanduser() if self.config.checkpoint else default_checkpoint()
        return path if path.is_file() else None

    def setup(self) -> None:
        """Load the network (the committed checkpoint unless ``checkpoint`` names one)."""
        from baselines.e2vid.checkpoint import load_model

        self.model, self.weights = load_model(self.config.checkpoint or None)

    def _ensure(self) -> None:
        if getattr(self, "model", None) is None:
            self.setup()

    def _extra(self, stack: Any, f: int) -> dict[str, Any]:
        return {"weights": {k: v for k, v in self.weights.items() if k != "net"}, "net": self.weights["net"],
                "windows": int(len(stack.frames)), "bin_factor": int(f),
                "events_per_window_median": float(np.median(stack.events_per_window)),
                "network_size": [int(stack.camera.width), int(stack.camera.height)]}


class E2VIDStitch(_E2VIDBase):
    """E2VID+ frames stitched into a panorama by OpenCV's Brown-Lowe pipeline (no GT poses)."""

    name = "e2vid-stitch"
    uses_gt_poses = False
    Config = E2VIDStitchConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Frames -> views -> registration -> equirectangular re-rendering."""
        from baselines.e2vid.project import render_equirect
        from baselines.e2vid.stitch import register_views
        from panoscan.geometry import Camera, matrix_to_quat

        cfg = self.config
        self._ensure()
        stack, f = _frames(self, scene, cfg)
        cam = stack.camera
        with self.stage("undistort"):
            idx = select_views(stack.t_us, first=_warmup(cfg, len(stack.frames)), every_us=cfg.view_every_s * 1e6,
                               min_views=cfg.min_views, max_views=cfg.max_views)
            views = [np.clip(stack.frames[i], 0.0, 1.0) for i in idx]
            pin = Camera(cam.width, cam.height, cam.K)
            if cam.distortion != "none":
                import cv2

                mx, my = cam.undistortion_maps()
                inside = (mx >= -0.5) & (mx < cam.width - 0.5) & (my >= -0.5) & (my < cam.height - 0.5)
                views = [cv2.remap(v, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for v in views]
            else:
                inside = np.ones((cam.height, cam.width), bool)
        mode = cfg.registration
        if mode == "auto":
            mode = "ecc" if min(cam.width, cam.height) < cfg.feature_min_px else "stitcher"
        extra = self._extra(stack, f)
        with self.stage("stitch"):
            if mode == "stitcher":
                res = register_views(views, matcher=cfg.matcher, range_width=cfg.range_width,
                                     min_side=cfg.min_side, features=cfg.features, conf_thresh=cfg.conf_thresh)
                kept = res.indices
                s = res.scale
                cams = []
                for Kk in res.K:  # back from the upsampled images to the view's pixels (centre-aligned)
                    Ks = Kk.copy()
                    Ks[0, 0] /= s
                    Ks[1, 1] /= s
                    Ks[0, 2] = (Ks[0, 2] + 0.5) / s - 0.5
                    Ks[1, 2] = (Ks[1, 2] + 0.5) / s - 0.5
                    cams.append(Camera(cam.width, cam.height, Ks))
                R = np.einsum("ji,njk->nik", res.R[0], res.R)  # relative to the first kept view
                extra.update({"stitch_timings": res.timings, "pairs_matched": res.pairs_matched,
                              "focal_px": [float(c.fx) for c in cams]})
            else:
                kept = np.arange(len(views))
                R = ecc_register(views, pin.K, model=cfg.ecc_model)
                cams = [pin] * len(views)
        extra.update({"registration": mode, "views": int(len(idx)), "views_kept": int(len(kept)),
                      "view_frames": [int(i) for i in idx[kept]]})
        with self.stage("render"):
            luma, mask = render_equirect([views[i] for i in kept], cams, R, scene.pano_shape,
                                         valid=[inside] * len(kept))
        t = stack.t_us[idx[kept]].astype(np.int64)
        q = matrix_to_quat(R)
        q[0] = (1.0, 0.0, 0.0, 0.0)
        return Reconstruction(luma=np.clip(luma, 0, 1), mask=mask, trajectory=(t, q), extra=extra)


class E2VIDGTPose(_E2VIDBase):
    """E2VID+ frames projected into the panorama with the ground-truth rotations (GT poses)."""

    name = "e2vid-gtpose"
    uses_gt_poses = True
    Config = E2VIDGTPoseConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Frames -> GT rotations at their times -> equirectangular blend."""
        from baselines.e2vid.project import render_equirect

        cfg = self.config
        self._ensure()
        stack, f = _frames(self, scene, cfg)
        first = _warmup(cfg, len(stack.frames))
        idx = np.arange(first, len(stack.frames), cfg.frame_stride)
        with self.stage("load_trajectory"):
            R = scene.rotations_at(stack.t_us[idx])
        with self.stage("render"):
            luma, mask = render_equirect([np.clip(stack.frames[i], 0, 1) for i in idx], [stack.camera] * len(idx),
                                         R, scene.pano_shape)
        extra = self._extra(stack, f)
        extra["frames_projected"] = int(len(idx))
        return Reconstruction(luma=np.clip(luma, 0, 1), mask=mask, extra=extra)
