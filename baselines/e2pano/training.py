"""Training E2Pano: the :class:`E2PanoTrainer` behind ``panoscan train e2pano``.

The generic loop is :func:`benchmark.training.run_training`; nothing here re-implements it.

Data: every train/val scene is mapped once with its ground-truth poses at the map resolution and cached
(:class:`benchmark.training.SceneCache`, derivation ``e2panomap``) with its ground truth resized to the map
(area average; the loss mask is the ground-truth coverage, eroded to the map pixels wholly inside it).
Training samples are drawn ``repeats`` times per scene per epoch, each with a random yaw shift and a random
mirror (exact augmentations, :mod:`baselines.e2pano.features`).

Loss (paper Eq. losses): ``w_l1 * L1 + w_edge * Sobel + w_freq * frequency`` (``benchmark.nn.losses``), L1
and Sobel masked to the coverage; the frequency loss sees the prediction with the uncovered pixels replaced
by the ground truth (so they add nothing). AdamW (0.9, 0.999), weight decay on weight matrices only; the
paper's schedule per step: linear warm-up ``lr_start -> lr_max`` over ``warmup_epochs``, cosine warm restarts
every ``cycle_epochs`` between ``lr_max`` and ``lr_min``; gradient clipping at ``grad_clip``.

Configs: ``paper`` is the paper's (512 x 1024 map, DINOv2-L, 12 x 1024 decoder, lr 5e-5 -> 5e-6); ``cpu`` is
sized for a 2-core CPU (128 x 256 map, AlexNet conv1-2 frozen, 4 x 256 decoder, the beyond-paper U-Net head
of :class:`~baselines.e2pano.model.UNetHead`) with a 20x higher learning
rate because it trains for a few hundred steps, not the paper's hundreds of epochs; ``tiny`` is for tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.e2pano.mapping import MappingConfig
from baselines.e2pano.model import ModelConfig
from panoscan.errors import PanoScanError

__all__ = ["E2PanoTrainConfig", "E2PanoTrainer", "TRAIN_CONFIGS", "model_config", "mapping_config",
           "FEATURES_VERSION"]

#: Bumped when the cached derivation (mapping, features) changes.
FEATURES_VERSION = 1
_MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ModelConfig))


@dataclass(frozen=True)
class E2PanoTrainConfig(ModelConfig):
    """One training configuration: the model's fields (inherited from ModelConfig, defaults there) + training's.

    Attributes:
        epochs, batch_size, val_batch_size: the loop's.
        repeats: training samples per scene per epoch (each differently augmented).
        augment: random yaw shift + mirror.
        lr_max, lr_min, lr_start, warmup_epochs, cycle_epochs: the schedule (see the module docstring).
        weight_decay, grad_clip: AdamW's decay and the max gradient norm.
        w_l1, w_edge, w_freq, freq_tau: loss weights and the frequency loss's tau.
        percentile: the event image's normalisation percentile.
        batch: events per rotation in the mapping.
        density_control: regional density control in the mapping.
        init_checkpoint: warm-start the model from this checkpoint ('' = from scratch).
        (the rest): :class:`~baselines.e2pano.model.ModelConfig`.
    """

    epochs: int = 60
    batch_size: int = 8
    val_batch_size: int = 4
    repeats: int = 4
    augment: bool = True
    lr_max: float = 1e-3
    lr_min: float = 1e-4
    lr_start: float = 1e-4
    warmup_epochs: int = 3
    cycle_epochs: int = 10
    weight_decay: float = 1e-2
    grad_clip: float = 0.5
    w_l1: float = 1.0
    w_edge: float = 0.5
    w_freq: float = 0.3
    freq_tau: float = 0.1
    percentile: float = 99.0
    batch: int = 100
    density_control: bool = False
    init_checkpoint: str = ""

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise PanoScanError(f"e2pano: repeats must be >= 1, got {self.repeats}")
        if not 0 < self.lr_min <= self.lr_max:
            raise PanoScanError(f"e2pano: need 0 < lr_min <= lr_max, got {self.lr_min}, {self.lr_max}")
        if self.cycle_epochs < 1 or self.warmup_epochs < 0:
            raise PanoScanError("e2pano: cycle_epochs must be >= 1 and warmup_epochs >= 0")
        if self.aux_channels not in (0, 3):
            raise PanoScanError(f"e2pano: aux_channels must be 0 or 3 (physics, coverage, log count), "
                                f"got {self.aux_channels}")
        model_config(self)  # validates the architecture


def model_config(cfg: Any) -> ModelConfig:
    """The :class:`ModelConfig` of a training config (or of a checkpoint's ``checkpoint_config`` dict)."""
    get = cfg.get if isinstance(cfg, dict) else (lambda k, d=None: getattr(cfg, k, d))
    kw = {k: get(k) for k in _MODEL_FIELDS if get(k) is not None}
    return ModelConfig(**kw)


def mapping_config(cfg: Any) -> MappingConfig:
    """The :class:`MappingConfig` of a training config (or a ``checkpoint_config`` dict)."""
    get = cfg.get if isinstance(cfg, dict) else (lambda k, d=None: getattr(cfg, k, d))
    return MappingConfig(height=int(get("map_height")), batch=int(get("batch", 100) or 100),
                         density_control=bool(get("density_control", False)))


_PAPER = dict(epochs=100, batch_size=8, repeats=1, lr_max=5e-5, lr_min=5e-6, lr_start=5e-6, map_height=512,
              encoder="dinov2_vitl14", enc_downsample=1, patch=16, d_model=1024, layers=12, heads=16,
              mlp_ratio=4.0, memory_pos=False, skip_head=False, aux_channels=0, enh_blocks=2)

#: The named configurations ``panoscan train e2pano --config NAME`` offers.
TRAIN_CONFIGS: dict[str, E2PanoTrainConfig] = {
    "cpu": E2PanoTrainConfig(unet_levels=4),
    "paper": E2PanoTrainConfig(**_PAPER),
    "tiny": E2PanoTrainConfig(epochs=2, batch_size=2, val_batch_size=2, repeats=2, map_height=32, patch=8,
                              d_model=32, layers=1, heads=2, head_channels=4, lr_max=3e-3, lr_min=3e-4,
                              lr_start=3e-4, warmup_epochs=0),
}


class _Maps:
    """A torch map-style dataset over cached mapped scenes (augmented when ``augment``)."""

    def __init__(self, items: list[dict[str, np.ndarray]], *, repeats: int, augment: bool, percentile: float):
        self.items, self.repeats, self.augment, self.percentile = items, repeats, augment, percentile

    def __len__(self) -> int:
        return len(self.items) * self.repeats

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        from baselines.e2pano.features import mirror, network_inputs, yaw_shift

        arrays = self.items[i % len(self.items)]
        if self.augment:
            W = arrays["count"].shape[-1]
            arrays = yaw_shift(arrays, int(torch.randint(0, W, (1,)).item()))
            if float(torch.rand(1).item()) < 0.5:
                arrays = mirror(arrays)
        x = network_inputs(arrays, percentile=self.percentile)
        out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in x.items()}
        out["gt"] = torch.from_numpy(np.ascontiguousarray(arrays["gt"][None], dtype=np.float32))
        out["mask"] = torch.from_numpy(np.ascontiguousarray(arrays["gt_mask"][None] > 0.5))
        return out


def _resize_gt(gt: np.ndarray, mask: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth area-averaged to the map, and the map pixels wholly inside its coverage."""
    import cv2

    H, W = shape
    if gt.shape == (H, W):
        return gt.astype(np.float32), mask.astype(np.float32)
    g = cv2.resize(gt.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    m = cv2.resize(mask.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA) > 0.999
    return g.astype(np.float32), m.astype(np.float32)


class E2PanoTrainer:
    """The :class:`benchmark.training.Trainer` of E2Pano (see the module docstring)."""

    configs = TRAIN_CONFIGS

    def build_model(self, cfg: E2PanoTrainConfig) -> Any:
        """The network with the pretrained frozen encoder (optionally warm-started from a checkpoint)."""
        from baselines.e2pano.model import E2PanoNet, build_encoder_for

        mc = model_config(cfg)
        net = E2PanoNet(mc, build_encoder_for(mc.encoder, pretrained=True))
        if cfg.init_checkpoint:
            from benchmark.training.checkpoints import load_checkpoint

            state, _ = load_checkpoint(cfg.init_checkpoint)
            net.load_state_dict(state)
        return net

    def scene_arrays(self, path: Path, cfg: E2PanoTrainConfig) -> dict[str, np.ndarray]:
        """Map one scene file with its ground-truth poses (the cached derivation)."""
        from baselines.e2pano.features import scene_raw
        from panoscan.format import Scene as SceneFile

        mcfg = mapping_config(cfg)
        with SceneFile(path) as sf:
            raw = scene_raw(sf, sf.trajectory, mcfg)
            gt, gm = _resize_gt(np.asarray(sf.gt_luma, np.float32), np.asarray(sf.gt_mask).astype(bool), mcfg.shape)
        raw["gt"], raw["gt_mask"] = gt, gm
        return raw

    def datasets(self, data_dir: Path, cfg: E2PanoTrainConfig, cache_dir: Path) -> tuple[Any, Any]:
        """Train and val datasets of mapped scenes (cached per scene)."""
        from benchmark.training import SceneCache, training_data

        data = training_data(data_dir)
        cache = SceneCache(cache_dir)
        key = {"mapping": dataclasses.asdict(mapping_config(cfg)), "version": FEATURES_VERSION}
        out = []
        for refs, aug, rep in ((data.train, cfg.augment, cfg.repeats), (data.val, False, 1)):
            items = []
            for ref in refs:
                def build(ref: Any = ref) -> dict[str, np.ndarray]:
                    return self.scene_arrays(ref.path, cfg)

                items.append(cache.get(ref.scene_id, ref.path, "e2panomap", key, build, scene_sha256=ref.sha256))
            out.append(_Maps(items, repeats=rep, augment=aug, percentile=cfg.percentile))
        return out[0], out[1]

    def loss(self, model: Any, batch: Any, cfg: E2PanoTrainConfig) -> tuple[Any, dict[str, float]]:
        """``w_l1 L1 + w_edge Sobel + w_freq frequency`` over the coverage (see the module docstring)."""
        import torch

        from benchmark.nn.losses import frequency_loss, masked_l1, sobel_edge_loss

        pred = model(batch).float()
        gt, mask = batch["gt"], batch["mask"]
        l1 = masked_l1(pred, gt, mask)
        total = cfg.w_l1 * l1
        parts = {"l1": float(l1.detach())}
        if cfg.w_edge:
            edge = sobel_edge_loss(pred, gt, mask)
            total = total + cfg.w_edge * edge
            parts["edge"] = float(edge.detach())
        if cfg.w_freq:
            freq = frequency_loss(torch.where(mask, pred, gt), gt, tau=cfg.freq_tau)
            total = total + cfg.w_freq * freq
            parts["freq"] = float(freq.detach())
        alpha = getattr(model, "alpha", None) if not hasattr(model, "module") else model.module.alpha
        if alpha is not None:
            parts["alpha"] = float(alpha)
        return total, parts

    def predict(self, model: Any, batch: Any, cfg: E2PanoTrainConfig) -> tuple[Any, Any, Any]:
        """Prediction, ground truth and coverage mask of a val batch (at the map resolution)."""
        return model(batch), batch["gt"], batch["mask"]

    def optimizer(self, model: Any, cfg: E2PanoTrainConfig) -> Any:
        """AdamW (0.9, 0.999), weight decay on weight matrices only."""
        import torch

        from baselines.e2pano.model import param_groups

        return torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr_max, betas=(0.9, 0.999))

    def scheduler(self, optimizer: Any, cfg: E2PanoTrainConfig, steps_per_epoch: int) -> Any:
        """The paper's warm-up + cosine warm restarts, per step."""
        import torch

        from baselines.e2pano.model import warm_restart_lr

        def factor(step: int) -> float:
            return warm_restart_lr(step, steps_per_epoch, cfg.warmup_epochs, cfg.cycle_epochs, cfg.lr_max,
                                   cfg.lr_min, cfg.lr_start) / cfg.lr_max

        return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)

    def checkpoint_config(self, cfg: E2PanoTrainConfig) -> dict[str, Any]:
        """What inference needs: the model's fields, the mapping's and the features' normalisation."""
        out = {k: getattr(cfg, k) for k in _MODEL_FIELDS}
        out.update(percentile=cfg.percentile, batch=cfg.batch, density_control=cfg.density_control,
                   features_version=FEATURES_VERSION)
        return out
