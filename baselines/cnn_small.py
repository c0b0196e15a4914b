"""``cnn-small``: a toy learned method: a 3-layer CNN from the GT-pose event image to the panorama's luma.

It exists to exercise ``panoscan train`` end to end (datasets, caches, checkpoints, resume, the run key by
checkpoint hash), not to compete. Input: three channels on the equirectangular panorama, all from the
events and the ground-truth trajectory (``uses_gt_poses = True``, so the leaderboard marks it):

1. the event count map (every event voted bilinearly at its GT direction), normalised by its
   ``percentile`` over the pixels with events (:func:`benchmark.images.normalise_event_map`);
2. the polarity-sum map, normalised the same way around mid-grey (signed);
3. the scan's coverage mask (:func:`panoscan.geometry.coverage_mask`).

Network: conv k x k (3 -> C) + ReLU, conv k x k (C -> C) + ReLU, conv 3 x 3 (C -> 1) + sigmoid, each padded
circularly in longitude and by replication in latitude (the panorama wraps around, the poles do not).
Training (``panoscan train cnn-small --config tiny|cpu``): masked L1 plus ``edge_weight`` times the Sobel
edge loss against the GT luma over the GT coverage mask, AdamW, cosine learning-rate decay per step; the
event features of each scene are cached per scene file and feature configuration
(:class:`benchmark.training.cache.SceneCache`).

Checkpoint (``--method-arg checkpoint=PATH``, a ``.safetensors`` file with its ``.json`` sidecar written by
``panoscan train``): the sidecar's ``checkpoint_config`` fixes the network and the features, so inference
computes exactly what training saw. The default, ``builtin:tiny``, is the checkpoint committed at
``baselines/weights/cnn_small_tiny.safetensors`` (trained by the recipe in ``baselines/weights/README.md``
on a generated tiny dataset); there is no untrained state: a missing or foreign checkpoint is an error.
The run key holds the checkpoint's sha256, not its path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import PanoScanError

__all__ = ["CNNSmall", "CNNSmallConfig", "CNNSmallTrainConfig", "CNNSmallTrainer", "event_features",
           "resolve_checkpoint", "BUILTIN_CHECKPOINTS"]

#: Checkpoints shipped in the repository, by the name ``builtin:NAME`` selects.
BUILTIN_CHECKPOINTS: dict[str, str] = {"tiny": "cnn_small_tiny.safetensors"}
_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def resolve_checkpoint(value: str) -> Path:
    """The checkpoint file a config value names: ``builtin:NAME`` or a path.

    Raises:
        PanoScanError: an unknown builtin name or a missing file.
    """
    from benchmark.training.checkpoints import resolve_checkpoint as resolve

    return resolve(value, BUILTIN_CHECKPOINTS, _WEIGHTS_DIR, who="cnn-small",
                   how_to_train="train one with `panoscan train cnn-small --data DIR --out RUN`")


def event_features(scene: Any, shape: tuple[int, int], *, percentile: float = 99.0, batch: int = 100,
                   chunk: int = 1_000_000) -> np.ndarray:
    """The 3 x H x W float32 input: normalised counts, normalised polarity sums, coverage.

    Args:
        scene: a :class:`panoscan.format.Scene` or a :class:`benchmark.Scene` with GT poses (anything with
            ``camera``, ``trajectory`` and ``iter_events``).
        shape: the panorama's (H, W).
        percentile: the normalisation percentile of both event maps.
        batch: events sharing one rotation.
        chunk: events read per step.
    """
    from benchmark.images import normalise_event_map
    from panoscan.geometry import coverage_mask, event_map

    h, w = int(shape[0]), int(shape[1])
    t_us, q = scene.trajectory
    camera = scene.camera
    count = np.zeros((h, w))
    signed = np.zeros((h, w))
    for ev in scene.iter_events(chunk):
        if len(ev):
            count += event_map(ev, camera, t_us, q, h, w, signed=False, bilinear=True, batch=batch)
            signed += event_map(ev, camera, t_us, q, h, w, signed=True, bilinear=True, batch=batch)
    cov = coverage_mask(camera, np.asarray(q), h, w).astype(np.float32)
    return np.stack([normalise_event_map(count, percentile), normalise_event_map(signed, percentile, signed=True),
                     cov]).astype(np.float32)


def _net(channels: int, kernel: int) -> Any:
    import torch
    from torch import nn

    class CNNSmallNet(nn.Module):
        """Three convolutions, circular padding in longitude, replicated in latitude; sigmoid output."""

        def __init__(self) -> None:
            super().__init__()
            self.conv1 = nn.Conv2d(3, channels, kernel)
            self.conv2 = nn.Conv2d(channels, channels, kernel)
            self.conv3 = nn.Conv2d(channels, 1, 3)

        @staticmethod
        def _pad(x: torch.Tensor, k: int) -> torch.Tensor:
            p = k // 2
            x = torch.nn.functional.pad(x, (p, p, 0, 0), mode="circular")
            return torch.nn.functional.pad(x, (0, 0, p, p), mode="replicate")

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = torch.relu(self.conv1(self._pad(x, kernel)))
            x = torch.relu(self.conv2(self._pad(x, kernel)))
            return torch.sigmoid(self.conv3(self._pad(x, 3)))

    return CNNSmallNet()


@dataclass(frozen=True)
class CNNSmallConfig:
    """Inference parameters (the network and features come from the checkpoint's sidecar).

    Attributes:
        checkpoint: ``builtin:tiny`` (the committed checkpoint) or a ``.safetensors`` path from ``panoscan train``.
        device: torch device.
        batch: events sharing one rotation in the event maps.
        chunk: events read per step.
    """

    checkpoint: str = "builtin:tiny"
    device: str = "cpu"
    batch: int = 100
    chunk: int = 1_000_000

    def __post_init__(self) -> None:
        if not self.checkpoint:
            raise PanoScanError("cnn-small: checkpoint must name a file or builtin:tiny")
        if self.batch < 1 or self.chunk < 1:
            raise PanoScanError(f"cnn-small: batch and chunk must be >= 1, got {self.batch}, {self.chunk}")


@dataclass(frozen=True)
class CNNSmallTrainConfig:
    """A training configuration of cnn-small (``panoscan train cnn-small --config NAME``).

    Attributes:
        epochs, batch_size: the loop's (global batch of whole panoramas).
        lr, weight_decay: AdamW's; the learning rate decays to ``lr_min_frac * lr`` (cosine, per step).
        channels, kernel: the network's width and first two kernels.
        percentile: the event maps' normalisation percentile.
        edge_weight: weight of the Sobel edge loss beside the masked L1.
        grad_clip: max gradient norm (0: none).
    """

    epochs: int = 10
    batch_size: int = 2
    lr: float = 3e-3
    weight_decay: float = 1e-4
    lr_min_frac: float = 0.1
    channels: int = 16
    kernel: int = 5
    percentile: float = 99.0
    edge_weight: float = 0.5
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        if self.kernel < 1 or self.kernel % 2 == 0 or self.channels < 1:
            raise PanoScanError(f"cnn-small: kernel must be odd >= 1 and channels >= 1, got {self.kernel}, "
                                f"{self.channels}")
        if not 0 < self.percentile <= 100:
            raise PanoScanError(f"cnn-small: percentile must be in (0, 100], got {self.percentile}")


class _Panoramas:
    """A map-style dataset of whole panoramas: (features 3 x H x W, gt 1 x H x W, mask 1 x H x W bool)."""

    def __init__(self, items: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> tuple[Any, Any, Any]:
        import torch

        x, g, m = self.items[i]
        return torch.from_numpy(x), torch.from_numpy(g[None]), torch.from_numpy(m[None])


class CNNSmallTrainer:
    """The :class:`benchmark.training.Trainer` of cnn-small."""

    configs = {"tiny": CNNSmallTrainConfig(epochs=40, batch_size=2, channels=8, lr=1e-2),
               "cpu": CNNSmallTrainConfig(epochs=8, batch_size=2, channels=16, lr=3e-3)}

    def build_model(self, cfg: CNNSmallTrainConfig) -> Any:
        """A fresh network."""
        return _net(cfg.channels, cfg.kernel)

    def datasets(self, data_dir: Path, cfg: CNNSmallTrainConfig, cache_dir: Path) -> tuple[Any, Any]:
        """Whole panoramas of the train and val splits, features cached per scene."""
        from benchmark.training import SceneCache, training_data
        from panoscan.format import Scene as SceneFile

        data = training_data(data_dir)
        cache = SceneCache(cache_dir)
        feat_cfg = {"percentile": cfg.percentile, "features": "count,signed,coverage", "version": 1}
        out = []
        for refs in (data.train, data.val):
            items = []
            for ref in refs:
                def build(ref: Any = ref) -> dict[str, np.ndarray]:
                    with SceneFile(ref.path) as sf:
                        gt = np.asarray(sf.gt_luma, dtype=np.float32)
                        return {"x": event_features(sf, gt.shape, percentile=cfg.percentile), "gt": gt,
                                "mask": np.asarray(sf.gt_mask).astype(bool)}

                arr = cache.get(ref.scene_id, ref.path, "cnnsmall", feat_cfg, build, scene_sha256=ref.sha256)
                items.append((arr["x"], arr["gt"], arr["mask"] & (arr["x"][2] > 0)))
            out.append(_Panoramas(items))
        return out[0], out[1]

    def loss(self, model: Any, batch: Any, cfg: CNNSmallTrainConfig) -> tuple[Any, dict[str, float]]:
        """Masked L1 + ``edge_weight`` x Sobel edge loss over the GT coverage."""
        from benchmark.nn.losses import masked_l1, sobel_edge_loss

        x, gt, mask = batch
        pred = model(x)
        l1 = masked_l1(pred, gt, mask)
        edge = sobel_edge_loss(pred, gt, mask)
        return l1 + cfg.edge_weight * edge, {"l1": float(l1.detach()), "edge": float(edge.detach())}

    def predict(self, model: Any, batch: Any, cfg: CNNSmallTrainConfig) -> tuple[Any, Any, Any]:
        """The prediction, GT and scored mask of a val batch."""
        x, gt, mask = batch
        return model(x), gt, mask

    def optimizer(self, model: Any, cfg: CNNSmallTrainConfig) -> Any:
        """AdamW."""
        import torch

        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def scheduler(self, optimizer: Any, cfg: CNNSmallTrainConfig, steps_per_epoch: int) -> Any:
        """Cosine decay from ``lr`` to ``lr_min_frac * lr`` over all steps."""
        import torch

        total = max(1, cfg.epochs * steps_per_epoch)
        lo = cfg.lr_min_frac

        return torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))

    def checkpoint_config(self, cfg: CNNSmallTrainConfig) -> dict[str, Any]:
        """What inference needs: the network's shape and the features' percentile."""
        return {"channels": cfg.channels, "kernel": cfg.kernel, "percentile": cfg.percentile,
                "features": "count,signed,coverage"}


class CNNSmall(Method):
    """A 3-layer CNN on the GT-pose event image (toy learned method; GT poses; needs a checkpoint)."""

    name = "cnn-small"
    requires = ("torch",)
    uses_gt_poses = True
    Config = CNNSmallConfig
    version = "1"

    @classmethod
    def trainer(cls) -> CNNSmallTrainer:
        """The trainer ``panoscan train cnn-small`` uses."""
        return CNNSmallTrainer()

    def checkpoint_path(self) -> Path:
        """The checkpoint file the configuration names."""
        return resolve_checkpoint(self.config.checkpoint)

    def checkpoint_file(self) -> Path:
        """The checkpoint whose sha256 enters the run key (``builtin:NAME`` resolved; a missing one is an error)."""
        return self.checkpoint_path()

    def setup(self) -> None:
        """Load the checkpoint (safetensors, never unpickled) and build the network it describes."""
        import torch

        from benchmark.training.checkpoints import load_checkpoint

        path = self.checkpoint_path()
        state, side = load_checkpoint(path, device=self.config.device)
        if side.get("method") != self.name:
            raise PanoScanError(f"cnn-small: {path} is a checkpoint of {side.get('method')!r}, not cnn-small")
        cc = side.get("checkpoint_config") or {}
        try:
            net = _net(int(cc["channels"]), int(cc["kernel"]))
            net.load_state_dict(state)
        except (KeyError, RuntimeError) as exc:
            raise PanoScanError(f"cnn-small: {path} does not fit the network ({exc})") from exc
        self._net = net.to(torch.device(self.config.device)).eval()
        self._percentile = float(cc.get("percentile", 99.0))
        self._side = side

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Event features with the GT poses, then the network."""
        import torch

        if not hasattr(self, "_net"):
            self.setup()
        h, w = scene.pano_shape
        with self.stage("features"):
            x = event_features(scene, (h, w), percentile=self._percentile, batch=self.config.batch,
                               chunk=self.config.chunk)
        with self.stage("network"):
            with torch.inference_mode():
                luma = self._net(torch.from_numpy(x)[None].to(self.config.device))[0, 0].float().cpu().numpy()
        side = self._side
        return Reconstruction(luma=luma, mask=x[2] > 0,
                              extra={"checkpoint_sha256": side.get("sha256"),
                                     "checkpoint_dataset": (side.get("dataset") or {}).get("name"),
                                     "checkpoint_epoch": side.get("epoch")})
