"""The method plugins: ``e2pano`` (ES-ICP front-end, the paper's full pipeline) and ``e2pano-gtpose`` (GT poses).

Per scene: front-end trajectory (``frontend``: ES-ICP, in its own world frame, returned in
``Reconstruction.trajectory`` so the harness gauge-aligns the panorama before scoring; or the scene's
ground-truth poses) -> spherical mapping at the checkpoint's map resolution -> network -> luma resized
(bilinear, longitude wrapping) to the scene's panorama shape. The mask is the coverage of the events: the
panorama pixels some pose of the trajectory sees (``panoscan.geometry.coverage_mask`` at the output size),
i.e. where the events can fall, including textureless parts that fired none.

The checkpoint (``checkpoint``: ``builtin:cpu`` = the one committed under ``baselines/e2pano/weights/``,
or a path) carries the whole network, its frozen encoder layers included, so no weight set needs to be
installed to run it. Stages timed: ``frontend``, ``map_events``, ``coverage``, ``features``,
``enhancement``, ``reconstruction`` (encoder + decoder + head), ``resize``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import PanoScanError

__all__ = ["E2Pano", "E2PanoGTPose", "E2PanoConfig", "BUILTIN_CHECKPOINTS", "resolve_checkpoint", "WEIGHTS_DIR"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: Checkpoints shipped with the package: ``builtin:NAME``.
BUILTIN_CHECKPOINTS: dict[str, str] = {"cpu": "e2pano_cpu.safetensors"}
FRONTENDS: tuple[str, ...] = ("es-icp", "gt")


def resolve_checkpoint(value: str) -> Path:
    """The checkpoint file a config value names (``builtin:NAME`` or a path).

    Raises:
        PanoScanError: an unknown builtin name or a missing file.
    """
    from benchmark.training.checkpoints import resolve_checkpoint as resolve

    return resolve(value, BUILTIN_CHECKPOINTS, WEIGHTS_DIR, who="e2pano",
                   how_to_train="train one with `make train-e2pano`, or `panoscan train e2pano --data DIR --out RUN`,")


@dataclass(frozen=True)
class E2PanoConfig:
    """Inference parameters.

    Attributes:
        checkpoint: ``builtin:cpu`` or a checkpoint path.
        device: torch device.
        threads: torch intra-op threads (0 = leave torch's setting).
        es_icp: ES-ICP parameters (a dict of :class:`baselines.es_icp.EsIcpConfig` fields).
        coverage_step_px: ``coverage_mask``'s pose step in panorama pixels (the mask's boundary accuracy).
    """

    checkpoint: str = "builtin:cpu"
    device: str = "cpu"
    threads: int = 0
    es_icp: dict[str, Any] = field(default_factory=dict)
    coverage_step_px: float = 1.0

    def __post_init__(self) -> None:
        if self.threads < 0:
            raise PanoScanError(f"e2pano: threads must be >= 0, got {self.threads}")
        if not self.coverage_step_px > 0:
            raise PanoScanError(f"e2pano: coverage_step_px must be > 0, got {self.coverage_step_px}")

    def __hash__(self) -> int:
        return hash((self.checkpoint, self.device, self.threads, tuple(sorted(self.es_icp.items())),
                     self.coverage_step_px))


def resize_luma(luma: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an equirectangular map with longitude wrap-around (pixel centres aligned)."""
    import cv2

    H, W = int(shape[0]), int(shape[1])
    h, w = luma.shape
    if (h, w) == (H, W):
        return luma.astype(np.float32)
    pad = np.concatenate([luma[:, -1:], luma, luma[:, :1]], axis=1).astype(np.float32)
    xs = (np.arange(W) + 0.5) * (w / W) - 0.5 + 1.0
    ys = (np.arange(H) + 0.5) * (h / H) - 0.5
    mx, my = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
    return cv2.remap(pad, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class _E2PanoBase(Method):
    requires = ("torch",)
    Config = E2PanoConfig
    version = "1"
    frontend = "es-icp"

    @classmethod
    def trainer(cls) -> Any:
        """The trainer ``panoscan train e2pano`` uses."""
        from baselines.e2pano.training import E2PanoTrainer

        return E2PanoTrainer()

    def checkpoint_file(self) -> Path:
        """The checkpoint whose sha256 enters the run key (``builtin:NAME`` resolved; a missing one is an error)."""
        return resolve_checkpoint(self.config.checkpoint)

    def setup(self) -> None:
        """Load the checkpoint (safetensors, sha256 checked against its sidecar) and build its network."""
        import torch

        from baselines.e2pano.model import E2PanoNet, build_encoder_for
        from baselines.e2pano.training import mapping_config, model_config
        from benchmark.training.checkpoints import load_checkpoint

        if self.config.threads:
            torch.set_num_threads(int(self.config.threads))
        path = resolve_checkpoint(self.config.checkpoint)
        state, side = load_checkpoint(path, device=self.config.device)
        if side.get("method") not in ("e2pano", "e2pano-gtpose"):
            raise PanoScanError(f"e2pano: {path} is a checkpoint of {side.get('method')!r}, not e2pano")
        cc = side.get("checkpoint_config") or {}
        try:
            mc = model_config(cc)
            net = E2PanoNet(mc, build_encoder_for(mc.encoder, pretrained=False))
            net.load_state_dict(state)
        except (KeyError, TypeError, RuntimeError) as exc:
            raise PanoScanError(f"e2pano: {path} does not fit the network ({exc})") from exc
        self._net = net.to(torch.device(self.config.device)).eval()
        self._mcfg = mapping_config(cc)
        self._percentile = float(cc.get("percentile", 99.0))
        self._side = side
        self._path = path

    def trajectory(self, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """The front-end's trajectory."""
        if self.frontend == "gt":
            return scene.trajectory
        from baselines.es_icp import estimate

        return estimate(scene, None, dict(self.config.es_icp) or None)

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Front-end, spherical mapping, enhancement + LSR, resize to the scene's panorama."""
        import torch

        from baselines.e2pano.features import network_inputs, scene_raw
        from panoscan.geometry import coverage_mask

        if not hasattr(self, "_net"):
            self.setup()
        h, w = scene.pano_shape
        with self.stage("frontend"):
            t_us, q = self.trajectory(scene)
        times: dict[str, float] = {}
        raw = scene_raw(scene, (t_us, q), self._mcfg, timings=times)
        for k, v in times.items():
            self.stage_timings[k] = self.stage_timings.get(k, 0.0) + v
        with self.stage("features"):
            x = network_inputs(raw, percentile=self._percentile)
            dev = torch.device(self.config.device)
            batch = {k: torch.from_numpy(v)[None].to(dev) for k, v in x.items()}
        net = self._net
        with torch.inference_mode():
            with self.stage("enhancement"):
                if net.enhance is not None:
                    batch["ev"] = net.enhance(batch["ev"])
            with self.stage("reconstruction"):
                enh, net.enhance = net.enhance, None  # already applied
                try:
                    pred = net(batch)[0, 0].float().cpu().numpy()
                finally:
                    net.enhance = enh
        with self.stage("resize"):
            luma = np.clip(resize_luma(pred, (h, w)), 0.0, 1.0)
        with self.stage("mask"):
            step = float(self.config.coverage_step_px)
            mask = coverage_mask(scene.camera, np.asarray(q, dtype=np.float64), h, w, max_step_px=step).astype(bool)
        side = self._side
        alpha = net.alpha
        return Reconstruction(
            luma=luma, mask=mask,
            trajectory=None if self.frontend == "gt" else (np.asarray(t_us, np.int64), np.asarray(q, np.float64)),
            extra={"checkpoint": str(self._path.name), "checkpoint_sha256": side.get("sha256"),
                   "checkpoint_epoch": side.get("epoch"), "checkpoint_dataset": (side.get("dataset") or {}).get("name"),
                   "map_shape": list(self._mcfg.shape), "events_mapped": int(raw["count"].sum()),
                   "alpha": None if alpha is None or not math.isfinite(alpha) else float(alpha),
                   "frontend": self.frontend})


class E2Pano(_E2PanoBase):
    """E2Pano (the paper's pipeline): ES-ICP front-end, spherical mapping, enhancement + LSR."""

    name = "e2pano"
    uses_gt_poses = False
    frontend = "es-icp"


class E2PanoGTPose(_E2PanoBase):
    """E2Pano on the ground-truth poses (the oracle row: what the front-end costs)."""

    name = "e2pano-gtpose"
    uses_gt_poses = True
    frontend = "gt"
