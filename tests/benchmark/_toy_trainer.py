"""A toy trainer for the training-loop tests (also run under torchrun by _ddp_toy.py)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from benchmark.api import Method


@dataclass(frozen=True)
class ToyConfig:
    epochs: int = 3
    batch_size: int = 4
    lr: float = 0.02
    n_train: int = 16
    interrupt_at: int = 0  # raise KeyboardInterrupt at this global step (tests only)


class ToyTrainer:
    configs = {"tiny": ToyConfig()}

    def __init__(self):
        self.calls = 0

    def build_model(self, cfg):
        return torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.ReLU(),
                                   torch.nn.Conv2d(4, 1, 3, padding=1))

    def datasets(self, data_dir, cfg, cache_dir):
        g = torch.Generator().manual_seed(1)
        x = torch.rand(cfg.n_train + 4, 1, 16, 32, generator=g)
        y = torch.nn.functional.avg_pool2d(x, 3, 1, 1)
        m = torch.ones_like(x, dtype=torch.bool)
        ds = torch.utils.data.TensorDataset(x, y, m)
        return (torch.utils.data.Subset(ds, range(cfg.n_train)),
                torch.utils.data.Subset(ds, range(cfg.n_train, cfg.n_train + 4)))

    def loss(self, model, batch, cfg):
        self.calls += 1
        if cfg.interrupt_at and self.calls == cfg.interrupt_at:
            raise KeyboardInterrupt
        x, y, m = batch
        loss = ((model(x) - y) ** 2).mean()
        return loss, {"mse": float(loss.detach())}

    def predict(self, model, batch, cfg):
        x, y, m = batch
        return model(x).clamp(0, 1), y, m

    def optimizer(self, model, cfg):
        return torch.optim.Adam(model.parameters(), lr=cfg.lr)

    def scheduler(self, opt, cfg, steps_per_epoch):
        return torch.optim.lr_scheduler.StepLR(opt, step_size=steps_per_epoch, gamma=0.5)

    def checkpoint_config(self, cfg):
        return {"channels": 4}


class Toy(Method):
    name = "toy"

    @classmethod
    def trainer(cls):
        return ToyTrainer()
