"""Training E2VID+ on PanoScan scenes stored with ``--frames`` (the ``Trainer`` of both e2vid plugins).

Data (:class:`SequenceDataset`): per scene (cached by :class:`benchmark.training.cache.SceneCache`) the
rendered frames binned ``bin_factor`` x ``bin_factor`` (mean of linear values) and encoded display-referred
(``sRGB_OETF(clip(frame, 0, 1))``, as the ground-truth luma), the events binned alike, and the ground-truth
rotation at each frame time (training may read ground truth; the methods do not). A sample is ``seq_len``
consecutive windows: targets every ``s``-th stored frame (``s`` drawn in ``1..max_stride`` per sample, so
windows hold from a fraction of an event per pixel to several, as the inference windows do), the events
between consecutive targets as 5-bin voxel grids, a random ``crop`` x ``crop`` crop, E2VID+'s noise
augmentation (Gaussian voxel noise of std ``noise_std`` and hot pixels, up to ``hot_pixel_fraction``), and
the flow from each target to the previous one, computed exactly from the two rotations and the camera
(rotation-only motion: no flow network).

Loss (E2VID+): LPIPS-VGG of every frame + ``tc_weight`` x temporal consistency from the ``tc_from``-th frame:
the L1 between the frame and the previous prediction warped by the known flow, weighted by
``exp(-50 (T_k - warp(T_{k-1}))^2)`` (occlusions and unexplained changes count less) and by the pixels the
flow keeps in the crop. Adam, learning rate 1e-4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["E2VIDTrainConfig", "E2VIDTrainer", "SequenceDataset", "scene_arrays", "rotation_flow",
           "CONFIGS"]


@dataclass(frozen=True)
class E2VIDTrainConfig:
    """A training configuration.

    Attributes:
        epochs, batch_size: the loop's (global batch of sequences).
        items_per_epoch: sequences per epoch (each drawn afresh: scene by index, the rest at random).
        val_items: validation sequences (fixed, centre crops).
        seq_len: windows per sequence (E2VID+: 40).
        crop: square crop side in network pixels (E2VID+: 112).
        max_stride: largest target stride in stored frames.
        bin_factor: sensor binning (as the methods' auto binning on davis240: 2).
        base_channels, num_encoders, num_bins: the network.
        lr: Adam's learning rate.
        tc_weight, tc_from: temporal consistency weight and first frame it applies to.
        noise_std, hot_pixel_fraction: noise augmentation.
        grad_clip: gradient norm clip.
        max_scenes: use at most this many train scenes (0 = all).
    """

    epochs: int = 200
    batch_size: int = 2
    items_per_epoch: int = 40
    val_items: int = 8
    seq_len: int = 8
    crop: int = 64
    max_stride: int = 8
    bin_factor: int = 2
    base_channels: int = 16
    num_encoders: int = 3
    num_bins: int = 5
    lr: float = 1e-4
    tc_weight: float = 2.0
    tc_from: int = 2
    noise_std: float = 0.1
    hot_pixel_fraction: float = 0.001
    grad_clip: float = 1.0
    max_scenes: int = 0

    def __post_init__(self) -> None:
        if self.seq_len < 1 or self.crop < 2 ** self.num_encoders or self.max_stride < 1:
            raise PanoScanError(f"e2vid training: need seq_len >= 1, crop >= {2 ** self.num_encoders} and "
                                f"max_stride >= 1, got {self.seq_len}, {self.crop}, {self.max_stride}")


#: Named training configurations.
CONFIGS: dict[str, E2VIDTrainConfig] = {
    "tiny": E2VIDTrainConfig(epochs=1, items_per_epoch=2, val_items=1, seq_len=3, crop=16, base_channels=4,
                             bin_factor=1, max_stride=2),
    "cpu": E2VIDTrainConfig(),
    "paper": E2VIDTrainConfig(epochs=200, items_per_epoch=2000, val_items=32, seq_len=40, crop=112,
                              base_channels=32, max_stride=8),
}


def scene_arrays(path: str | Path, bin_factor: int) -> dict[str, np.ndarray]:
    """What training needs of one scene with stored frames (binned frames, events, rotations, camera).

    Raises:
        PanoScanError: the scene has no stored frames (generate with ``--frames``).
    """
    from panoscan.format import Scene
    from renderers.color import srgb_encode

    f = int(bin_factor)
    with Scene(path) as sc:
        if not sc.has_frames:
            raise PanoScanError(f"{path}: no stored frames; e2vid training needs scenes generated with --frames")
        cam = sc.camera
        h, w = cam.height // f, cam.width // f
        n = sc.num_frames
        targets = np.empty((n, h, w), np.float16)
        for i0 in range(0, n, 64):
            fr = sc.frames(i0, min(n, i0 + 64))[:, :h * f, :w * f].astype(np.float32)
            fr = fr.reshape(len(fr), h, f, w, f).mean(axis=(2, 4))
            targets[i0:i0 + len(fr)] = srgb_encode(np.clip(fr, 0.0, 1.0))
        t_frames = np.asarray(sc.frames_t, dtype=np.int64)
        ev = sc.events()
        R = sc.rotations_at(t_frames).astype(np.float32)
    keep = (ev["x"] // f < w) & (ev["y"] // f < h)
    ev = ev[keep]
    K = cam.with_size(w, h) if f > 1 else cam
    return {"targets": targets, "t_frames": t_frames, "x": (ev["x"] // f).astype(np.uint16),
            "y": (ev["y"] // f).astype(np.uint16), "t": ev["t"].astype(np.int64), "p": ev["p"].astype(np.int8),
            "R": R, "K": np.asarray(K.K, np.float64),
            "dist": np.asarray(K.dist_coeffs or (0.0,) * 5, np.float64),
            "dist_model": np.asarray(K.distortion)}


def rotation_flow(camera: Any, R_prev: np.ndarray, R_cur: np.ndarray, x0: int, y0: int, size: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of a crop of the current frame was in the previous frame (rotation-only motion).

    Args:
        camera: the (binned) camera.
        R_prev: camera-to-world rotation of the previous frame.
        R_cur: camera-to-world rotation of the current frame.
        x0: the crop's first column.
        y0: the crop's first row.
        size: the crop's side.

    Returns:
        (grid [size, size, 2] as grid_sample coordinates in [-1, 1] of the previous frame's crop,
        valid [size, size] bool: the source lies inside the crop and in front of the camera).
    """
    b = camera.bearings()[y0:y0 + size, x0:x0 + size].reshape(-1, 3)
    d_prev = b @ (R_prev.T @ R_cur).T
    px, ok = camera.project(d_prev)
    gx = (px[:, 0] - x0 + 0.5) / size * 2 - 1
    gy = (px[:, 1] - y0 + 0.5) / size * 2 - 1
    ok &= (np.abs(gx) <= 1) & (np.abs(gy) <= 1)
    grid = np.stack([gx, gy], axis=-1).reshape(size, size, 2).astype(np.float32)
    return grid, ok.reshape(size, size)


@dataclass
class _SceneData:
    arrays: dict[str, np.ndarray]
    camera: Any = field(default=None)


class SequenceDataset:
    """Map-style dataset of training sequences (see the module docstring); items are dicts of tensors."""

    def __init__(self, scenes: list[dict[str, np.ndarray]], cfg: E2VIDTrainConfig, *, n_items: int,
                 train: bool) -> None:
        from panoscan.geometry import Camera

        if not scenes:
            raise PanoScanError("e2vid training: no scenes")
        self.cfg = cfg
        self.train = train
        self.n_items = int(n_items)
        self.scenes = []
        for a in scenes:
            h, w = a["targets"].shape[1:]
            model = str(a["dist_model"])
            coeffs = tuple(float(c) for c in a["dist"]) if model != "none" else ()
            self.scenes.append(_SceneData(a, Camera(w, h, a["K"], model, coeffs)))

    def __len__(self) -> int:
        return self.n_items

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        from baselines.e2vid.voxel import voxel_grid

        cfg = self.cfg
        rng = np.random.default_rng() if self.train else np.random.default_rng(1000 + index)
        if self.train:  # the loop seeds and restores numpy's global state: draw from it for exact resume
            rng = np.random.default_rng(np.random.randint(0, 2 ** 31 - 1))
        sd = self.scenes[index % len(self.scenes)]
        a = sd.arrays
        n, h, w = a["targets"].shape
        L = cfg.seq_len
        s = int(rng.integers(1, cfg.max_stride + 1))
        while s > 1 and (L + 1) * s >= n:
            s -= 1
        if (L + 1) * s >= n:
            raise PanoScanError(f"e2vid training: a scene has {n} frames, a sequence needs {L + 1}")
        j0 = int(rng.integers(0, n - L * s)) if self.train else (n - L * s) // 2
        idx = j0 + s * np.arange(L + 1)
        c = min(cfg.crop, h, w)
        c -= c % (2 ** cfg.num_encoders)
        x0 = int(rng.integers(0, w - c + 1)) if self.train else (w - c) // 2
        y0 = int(rng.integers(0, h - c + 1)) if self.train else (h - c) // 2
        t = a["t"]
        bounds = np.searchsorted(t, a["t_frames"][idx], side="right")
        vox = np.zeros((L, cfg.num_bins, c, c), np.float32)
        ev_dtype = np.dtype([("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8)])
        for m in range(L):
            i0, i1 = bounds[m], bounds[m + 1]
            xs, ys = a["x"][i0:i1].astype(np.int64) - x0, a["y"][i0:i1].astype(np.int64) - y0
            inside = (xs >= 0) & (xs < c) & (ys >= 0) & (ys < c)
            ev = np.zeros(int(inside.sum()), ev_dtype)
            ev["x"], ev["y"] = xs[inside], ys[inside]
            ev["t"], ev["p"] = t[i0:i1][inside], a["p"][i0:i1][inside]
            vox[m] = voxel_grid(ev, cfg.num_bins, c, c)
        if self.train and cfg.noise_std > 0:
            vox += rng.normal(0.0, cfg.noise_std, vox.shape).astype(np.float32)
        if self.train and cfg.hot_pixel_fraction > 0:
            k = int(rng.integers(0, int(math.ceil(cfg.hot_pixel_fraction * c * c)) + 1))
            if k:
                hy, hx = rng.integers(0, c, k), rng.integers(0, c, k)
                vox[:, :, hy, hx] += rng.normal(0.0, cfg.noise_std, (1, 1, k)).astype(np.float32)
        tgt = a["targets"][idx[1:], y0:y0 + c, x0:x0 + c].astype(np.float32)
        grids = np.zeros((L, c, c, 2), np.float32)
        valid = np.zeros((L, c, c), np.float32)
        for m in range(1, L):
            g, ok = rotation_flow(sd.camera, a["R"][idx[m]].astype(np.float64),
                                  a["R"][idx[m + 1]].astype(np.float64), x0, y0, c)
            grids[m], valid[m] = g, ok
        return {"voxel": torch.from_numpy(vox), "target": torch.from_numpy(tgt)[:, None],
                "grid": torch.from_numpy(grids), "valid": torch.from_numpy(valid)[:, None]}


class E2VIDTrainer:
    """The :class:`benchmark.training.Trainer` of the e2vid plugins."""

    configs = CONFIGS

    def __init__(self) -> None:
        self._lpips: Any = None

    def build_model(self, cfg: E2VIDTrainConfig) -> Any:
        """A fresh :class:`~baselines.e2vid.model.E2VIDNet` (E2VID+: no final activation, raw voxels)."""
        from baselines.e2vid.model import E2VIDNet

        return E2VIDNet(self._net_config(cfg))

    @staticmethod
    def _net_config(cfg: E2VIDTrainConfig) -> Any:
        from baselines.e2vid.model import NetConfig

        return NetConfig(num_bins=cfg.num_bins, base_channels=cfg.base_channels, num_encoders=cfg.num_encoders)

    def datasets(self, data_dir: Path, cfg: E2VIDTrainConfig, cache_dir: Path) -> tuple[Any, Any]:
        """Train and val :class:`SequenceDataset` over the folder's splits (per-scene caches built here)."""
        from benchmark.training import SceneCache, training_data

        data = training_data(data_dir)
        cache = SceneCache(cache_dir)
        train_refs = list(data.train)[: cfg.max_scenes or None]

        def load(ref: Any) -> dict[str, np.ndarray]:
            return cache.get(ref.scene_id, ref.path, "e2vid_frames", {"bin_factor": cfg.bin_factor, "v": 1},
                             lambda: scene_arrays(ref.path, cfg.bin_factor), scene_sha256=ref.sha256)

        train = SequenceDataset([load(r) for r in train_refs], cfg, n_items=cfg.items_per_epoch, train=True)
        val = SequenceDataset([load(r) for r in data.val], cfg, n_items=cfg.val_items, train=False)
        return train, val

    def _run(self, model: Any, batch: dict[str, Any]) -> Any:
        import torch

        vox = batch["voxel"]
        states = None
        preds = []
        for m in range(vox.shape[1]):
            img, states = model(vox[:, m], states)
            preds.append(img)
        return torch.stack(preds, dim=1)  # N x L x 1 x c x c

    def loss(self, model: Any, batch: dict[str, Any], cfg: E2VIDTrainConfig) -> tuple[Any, dict[str, float]]:
        """LPIPS-VGG over the sequence + ``tc_weight`` x temporal consistency (see the module docstring)."""
        import torch
        import torch.nn.functional as F

        if self._lpips is None:
            from benchmark.nn.losses import LPIPSLoss

            self._lpips = LPIPSLoss("vgg").to(batch["voxel"].device)
        pred = self._run(model, batch)
        tgt = batch["target"]
        n, L = pred.shape[:2]
        lp = self._lpips(pred.flatten(0, 1), tgt.flatten(0, 1))
        tc = pred.new_zeros(())
        if L > cfg.tc_from and cfg.tc_weight > 0:
            ks = list(range(max(1, cfg.tc_from), L))
            prev = torch.cat([pred[:, k - 1] for k in ks])
            prev_t = torch.cat([tgt[:, k - 1] for k in ks])
            cur = torch.cat([pred[:, k] for k in ks])
            cur_t = torch.cat([tgt[:, k] for k in ks])
            grid = torch.cat([batch["grid"][:, k] for k in ks])
            valid = torch.cat([batch["valid"][:, k] for k in ks])
            wp = F.grid_sample(prev, grid, mode="bilinear", padding_mode="border", align_corners=False)
            wt = F.grid_sample(prev_t, grid, mode="bilinear", padding_mode="border", align_corners=False)
            wgt = valid * torch.exp(-50.0 * (cur_t - wt) ** 2)
            tc = (wgt * (cur - wp).abs()).sum() / wgt.sum().clamp_min(1.0)
        total = lp + cfg.tc_weight * tc
        return total, {"lpips": float(lp.detach()), "tc": float(tc.detach())}

    def predict(self, model: Any, batch: dict[str, Any], cfg: E2VIDTrainConfig) -> tuple[Any, Any, Any]:
        """The last frame of each validation sequence, clipped to [0, 1], against its target."""
        pred = self._run(model, batch)
        return pred[:, -1].clamp(0, 1), batch["target"][:, -1], None

    def optimizer(self, model: Any, cfg: E2VIDTrainConfig) -> Any:
        """Adam (E2VID+: 1e-4)."""
        import torch

        return torch.optim.Adam(model.parameters(), lr=cfg.lr)

    def scheduler(self, optimizer: Any, cfg: E2VIDTrainConfig, steps_per_epoch: int) -> Any:
        """None: a constant learning rate (E2VID+'s StepLR has gamma 1)."""
        return None

    def checkpoint_config(self, cfg: E2VIDTrainConfig) -> dict[str, Any]:
        """The network's shape and the binning it was trained at."""
        return {"net": self._net_config(cfg).to_dict(), "bin_factor": cfg.bin_factor}
