"""The generic training loop behind ``panoscan train``: one loop for every learned method.

A learned method's class exposes ``trainer()`` (a classmethod) returning a :class:`Trainer`; nothing here
branches on a method's name. :func:`run_training` then does the rest: seeds, the dataset's train and val
splits, the optimizer and scheduler, epochs of shuffled global batches with a progress bar (loss, steps/s,
ETA), per-epoch validation with the benchmark's own :func:`benchmark.metrics.psnr` / :func:`ssim` (masked),
``log.csv`` and ``curves.png``, a checkpoint every epoch and at the end, exact ``resume``, a clean stop on
Ctrl-C or after ``max_hours`` (at an epoch boundary), and DistributedDataParallel when started by
``torchrun`` (gloo on CPU, nccl on CUDA).

Run folder (``out``)::

    run.json                     what was asked: method, config, options, dataset identity
    log.csv, curves.png          one row / point per epoch (rewritten from the state after every epoch)
    checkpoints/epoch_0003.safetensors + .json   the model after epoch 3 (the last ``keep`` are kept)
    checkpoints/train_state.safetensors + .json  model + optimizer + scheduler + RNG + epoch + history
    final.safetensors + final.json               the model at the end (what a method loads)
    cache/                                       per-scene caches (:class:`benchmark.training.cache.SceneCache`)

Determinism: the order of an epoch's samples is a permutation drawn from ``(seed, epoch)`` alone, cut
into global batches of ``cfg.batch_size`` (the last incomplete one dropped); under ``torchrun`` with K
processes, process r takes samples r, r + K, ... of each global batch, so K processes with batch B/K each see
the same global batches as one process with batch B. Resume restores the model, the optimizer, the
scheduler and the torch / numpy / python RNG states saved after the last complete epoch.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from benchmark.training.checkpoints import (
    load_training_state,
)
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["Trainer", "TrainOptions", "TrainResult", "run_training", "get_trainer", "epoch_batches",
           "TRAINER_ATTRS", "plot_curves"]

#: What a trainer must provide (checked by :func:`get_trainer`).
TRAINER_ATTRS: tuple[str, ...] = ("configs", "build_model", "datasets", "loss", "predict", "optimizer",
                                  "scheduler", "checkpoint_config")


@runtime_checkable
class Trainer(Protocol):
    """What a learned method provides for training (returned by its class's ``trainer()``).

    ``configs`` maps names (``"tiny"``, ``"cpu"``, ``"paper"``...) to frozen dataclass instances; each must
    have ``epochs`` and ``batch_size`` (global batch) fields and may have ``grad_clip`` (max gradient norm)
    and ``val_batch_size``. The loop calls, in order: :meth:`datasets` (once; build per-scene caches there,
    not lazily in ``__getitem__``: under torchrun process 0 builds them before the others read them),
    :meth:`build_model`, :meth:`optimizer`, :meth:`scheduler`, then per step :meth:`loss` and per val batch
    :meth:`predict`.
    """

    configs: Mapping[str, Any]

    def build_model(self, cfg: Any) -> Any:
        """A fresh ``torch.nn.Module`` for ``cfg`` (the loop moves it to the device)."""

    def datasets(self, data_dir: Path, cfg: Any, cache_dir: Path) -> tuple[Any, Any]:
        """``(train, val)`` torch map-style Datasets over the folder's train and val splits.

        Items are tensors or (nested dicts / tuples of) tensors; the default collate stacks them.
        :func:`benchmark.training.data.training_data` lists the splits' scenes with their sha256, and
        :class:`benchmark.training.cache.SceneCache` (rooted at ``cache_dir``) caches derived arrays.
        """

    def loss(self, model: Any, batch: Any, cfg: Any) -> tuple[Any, dict[str, float]]:
        """``(loss, parts)``: the scalar loss to minimise and named float terms to log.

        Call ``model(...)`` (its forward), not its submodules: under torchrun ``model`` is the
        DistributedDataParallel wrapper, whose gradient hooks only run through its forward.
        """

    def predict(self, model: Any, batch: Any, cfg: Any) -> tuple[Any, Any, Any]:
        """``(pred, gt, mask)`` for validation: N x 1 x H x W tensors in [0, 1], mask bool or None.

        Called under ``torch.no_grad()`` with the unwrapped model in eval mode; a None mask scores all pixels.
        """

    def optimizer(self, model: Any, cfg: Any) -> Any:
        """The ``torch.optim.Optimizer`` over ``model``'s parameters."""

    def scheduler(self, optimizer: Any, cfg: Any, steps_per_epoch: int) -> Any:
        """A learning-rate scheduler stepped once per optimizer step, or None."""

    def checkpoint_config(self, cfg: Any) -> dict[str, Any]:
        """What the method needs to rebuild the model from a checkpoint.

        Stored in the sidecar as ``checkpoint_config``; the method's inference side reads it back.
        """


@dataclass(frozen=True)
class TrainOptions:
    """How to run the loop (the training configuration itself is the trainer's ``configs[name]``).

    Attributes:
        epochs: overrides the configuration's ``epochs`` (with ``resume``: train on up to this epoch).
        resume: continue the run in ``out`` from its last complete epoch.
        device: ``cpu``, ``cuda`` or ``cuda:N`` (under torchrun, CUDA uses the process's ``LOCAL_RANK``).
        threads: torch intra-op threads of each process (None: torch's default).
        seed: seeds torch, numpy and python, and the per-epoch sample order.
        max_hours: stop after the epoch whose end leaves less than one more epoch's time in this budget
            (wall time of this invocation).
        bf16: bfloat16 autocast around the forward and loss (CPU or CUDA).
        num_workers: DataLoader worker processes.
        keep: how many per-epoch model checkpoints to keep (the newest; ``final`` is kept apart).
        progress: show the progress bar (process 0 only).
    """

    epochs: int | None = None
    resume: bool = False
    device: str = "cpu"
    threads: int | None = None
    seed: int = 0
    max_hours: float | None = None
    bf16: bool = False
    num_workers: int = 0
    keep: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs is not None and self.epochs < 1:
            raise PanoScanError(f"epochs must be >= 1, got {self.epochs}")
        if self.threads is not None and self.threads < 1:
            raise PanoScanError(f"threads must be >= 1, got {self.threads}")
        if self.max_hours is not None and not (math.isfinite(self.max_hours) and self.max_hours > 0):
            raise PanoScanError(f"max_hours must be a positive number, got {self.max_hours}")
        if self.num_workers < 0 or self.keep < 1:
            raise PanoScanError(f"num_workers must be >= 0 and keep >= 1, got {self.num_workers}, {self.keep}")
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            raise PanoScanError(f"device must be cpu, cuda or cuda:N, got {self.device!r}")


@dataclass
class TrainResult:
    """What a training run left.

    Attributes:
        run_dir: the run folder.
        checkpoint: the model checkpoint to use (``final.safetensors``, or the last complete epoch's when
            the run stopped early); None when no epoch completed.
        sha256: that checkpoint's sha256.
        epoch: epochs completed.
        stopped: ``done``, ``max_hours`` or ``interrupted``.
        history: one dict per epoch (``epoch``, ``loss``, ``val_psnr``, ``val_ssim``, ``lr``, ...).
    """

    run_dir: Path
    checkpoint: Path | None
    sha256: str | None
    epoch: int
    stopped: str
    history: list[dict[str, Any]] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------------------
def get_trainer(method: str | type) -> tuple[str, type, Any]:
    """The method's ``(name, class, trainer)``; the method is a registry name or a Method class.

    Raises:
        PanoScanError: the method has no ``trainer()``, or its trainer lacks one of :data:`TRAINER_ATTRS`.
    """
    if isinstance(method, str):
        from panoscan import registry

        name, cls = method, registry.get("methods", method)
    else:
        cls = method
        name = getattr(cls, "name", "") or cls.__name__
    make = getattr(cls, "trainer", None)
    if make is None:
        raise PanoScanError(f"method {name!r} is not trainable: its class has no trainer() (only learned "
                            "methods are; see docs/PLUGINS.md)")
    trainer = make()
    missing = [a for a in TRAINER_ATTRS if not hasattr(trainer, a)]
    if missing:
        raise PanoScanError(f"method {name!r}: its trainer lacks {', '.join(missing)}")
    return name, cls, trainer


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> list[list[int]]:
    """This process's sample indices of each global batch of an epoch.

    A permutation of ``range(n)`` drawn from ``(seed, epoch)`` only, cut into ``n // batch_size`` global
    batches (the rest dropped); process ``rank`` of ``world`` takes every ``world``-th sample of each.
    """
    import torch

    if batch_size % world:
        raise PanoScanError(f"batch_size {batch_size} is not a multiple of the {world} processes")
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    perm = torch.randperm(n, generator=g).tolist()
    return [perm[b * batch_size + rank:(b + 1) * batch_size:world] for b in range(n // batch_size)]


def plot_curves(history: Sequence[Mapping[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Draw train loss and val PSNR per epoch into a PNG (matplotlib when installed, else OpenCV)."""
    path = Path(path)
    ep = [int(r["epoch"]) for r in history]
    loss = [float(r["loss"]) for r in history]
    vp = [float(r.get("val_psnr", float("nan"))) for r in history]
    try:
        import matplotlib

        if not isinstance(matplotlib, types.ModuleType):
            # colour-science's plotting puts a MagicMock in sys.modules when matplotlib is not installed
            raise ImportError("matplotlib is a stand-in, not the package")
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None
    if plt is not None:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        axes[0].plot(ep, loss, "o-")
        axes[0].set(xlabel="epoch", ylabel="train loss", yscale="log" if min(loss, default=1) > 0 else "linear")
        axes[1].plot(ep, vp, "o-", color="tab:green")
        axes[1].set(xlabel="epoch", ylabel="val PSNR (dB)")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path
    import cv2

    panel_w, panel_h, pad = 420, 300, 50
    img = np.full((panel_h, 2 * panel_w, 3), 255, np.uint8)
    for k, (name, ys, colour) in enumerate((("train loss", loss, (200, 90, 30)),
                                            ("val PSNR (dB)", vp, (40, 150, 40)))):
        x0, x1, y0, y1 = k * panel_w + pad, (k + 1) * panel_w - 15, 25, panel_h - pad
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, name, (x0, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "epoch", ((x0 + x1) // 2 - 20, panel_h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        pts = [(e, y) for e, y in zip(ep, ys) if math.isfinite(y)]
        if not pts:
            continue
        lo, hi = min(y for _, y in pts), max(y for _, y in pts)
        if hi - lo < 1e-12:
            lo, hi = lo - 0.5 * abs(lo or 1) * 0.1, hi + 0.5 * abs(hi or 1) * 0.1
        e0, e1 = min(ep), max(max(ep), min(ep) + 1)

        def xy(e: float, y: float, x0: int = x0, x1: int = x1, y0: int = y0, y1: int = y1, lo: float = lo,
               hi: float = hi, e0: float = e0, e1: float = e1) -> tuple[int, int]:
            return (int(x0 + (e - e0) / (e1 - e0) * (x1 - x0)), int(y1 - (y - lo) / (hi - lo) * (y1 - y0)))

        for frac in (0.0, 0.5, 1.0):
            val = lo + frac * (hi - lo)
            _, yy = xy(e0, val)
            cv2.putText(img, f"{val:.3g}", (k * panel_w + 2, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0),
                        1, cv2.LINE_AA)
        for e in sorted({e0, e1, *ep[:: max(1, len(ep) // 6)]}):
            xx, _ = xy(e, lo)
            cv2.putText(img, str(e), (xx - 4, y1 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        prev = None
        for e, y in pts:
            p = xy(e, y)
            if prev is not None:
                cv2.line(img, prev, p, colour, 2, cv2.LINE_AA)
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
            prev = p
    cv2.imwrite(str(path), img)
    return path


def _write_log(history: Sequence[Mapping[str, Any]], run_dir: Path) -> None:
    if not history:
        return
    cols: list[str] = []
    for row in history:
        cols += [k for k in row if k not in cols]
    tmp = run_dir / "log.csv.partial"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for row in history:
            w.writerow({k: row.get(k, "") for k in cols})
    os.replace(tmp, run_dir / "log.csv")
    part = run_dir / "curves.partial.png"
    try:
        plot_curves(history, part)
        os.replace(part, run_dir / "curves.png")
    except Exception as exc:  # the curve is a convenience: a drawing failure never stops training
        part.unlink(missing_ok=True)
        print(f"warning: curves.png not drawn ({type(exc).__name__}: {exc}); log.csv has the numbers",
              file=sys.stderr, flush=True)


class _Dist:
    """The torchrun environment (one process when ``WORLD_SIZE`` is unset or 1)."""

    def __init__(self, device: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = device
        if self.world > 1:
            import torch.distributed as dist

            if device.startswith("cuda"):
                self.device = f"cuda:{self.local_rank}"
            if not dist.is_initialized():
                dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def mean(self, values: Sequence[float]) -> list[float]:
        """Means over processes of a few floats."""
        if self.world == 1:
            return [float(v) for v in values]
        import torch
        import torch.distributed as dist

        t = torch.tensor([float(v) for v in values], dtype=torch.float64)
        dist.all_reduce(t)
        return (t / self.world).tolist()

    def any(self, flag: bool) -> bool:
        return bool(self.mean([1.0 if flag else 0.0])[0] > 0)

    def close(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def _check_cfg(name: str, config: str, cfg: Any) -> None:
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise PanoScanError(f"{name}: training config {config!r} must be a dataclass instance")
    for attr in ("epochs", "batch_size"):
        if not isinstance(getattr(cfg, attr, None), int) or getattr(cfg, attr) < 1:
            raise PanoScanError(f"{name}: training config {config!r} needs a positive int field {attr!r}")


def _training_config(name: str, trainer: Any, config: str, opts: TrainOptions,
                     overrides: Mapping[str, Any] | None) -> Any:
    """The named training config with ``overrides`` and ``opts.epochs`` applied, checked before and after.

    Kept apart so :func:`run_training` reads as setup, epochs, write-out.
    """
    from panoscan.config import apply_overrides

    configs = dict(trainer.configs)
    if config not in configs:
        raise unknown_name(f"{name} training config", config, sorted(configs))
    cfg = configs[config]
    _check_cfg(name, config, cfg)
    if overrides:
        cfg = apply_overrides(cfg, dict(overrides))
    if opts.epochs is not None:
        cfg = dataclasses.replace(cfg, epochs=int(opts.epochs))
    _check_cfg(name, config, cfg)
    return cfg


def _check_resume(run_dir: Path, state_path: Path, opts: TrainOptions, main: bool, ask: Mapping[str, Any],
                  identity: Mapping[str, Any]) -> Any:
    """Refuse a run folder that does not fit the call; return the saved training state when resuming.

    Process 0 refuses an existing run without ``resume``; with ``resume`` the saved run must have the same
    method, config (epochs aside), seed, world size and dataset, so a resumed run continues the same one.

    Returns:
        The loaded training state, or None when not resuming.
    """
    resumed = None
    if main:
        if state_path.exists() and not opts.resume:
            raise PanoScanError(f"{run_dir} already holds a training run; continue it with --resume or "
                                "choose another --out")
    if opts.resume:
        if not state_path.exists():
            raise PanoScanError(f"--resume: {run_dir} holds no training state ({state_path} missing)")
        resumed, side = load_training_state(state_path)
        before = side.get("run", {})
        for key in ("method", "config_name", "seed", "world_size"):
            if before.get(key) != ask[key]:
                raise PanoScanError(f"--resume: the run in {run_dir} has {key}={before.get(key)!r}, this "
                                    f"call {ask[key]!r}")
        if (before.get("dataset") or {}).get("manifest_sha256") != identity["manifest_sha256"]:
            raise PanoScanError(f"--resume: the run in {run_dir} was trained on another dataset "
                                f"({(before.get('dataset') or {}).get('data_dir')})")
        prev_cfg = dict(before.get("config") or {})
        now_cfg = dict(ask["config"])
        prev_cfg.pop("epochs", None)
        now_cfg.pop("epochs", None)
        if prev_cfg != now_cfg:
            raise PanoScanError(f"--resume: the training config differs from the run's in {run_dir} "
                                "(only epochs may change)")
    return resumed


# ----------------------------------------------------------------------------------------------------------
def run_training(method: str | type, data_dir: str | os.PathLike[str], out: str | os.PathLike[str], *,
                 config: str = "cpu", options: TrainOptions | None = None,
                 overrides: Mapping[str, Any] | None = None) -> TrainResult:
    """Train a learned method on a dataset folder's train split, validating on its val split every epoch.

    Args:
        method: a registry name or a Method class with ``trainer()``.
        data_dir: the dataset folder.
        out: the run folder (created; refused when it holds a run and ``resume`` is not set).
        config: the name of one of the trainer's ``configs``.
        options: how to run (:class:`TrainOptions`).
        overrides: field -> value changes to the named training config (``key=value`` from the CLI).

    Returns:
        :class:`TrainResult`; on Ctrl-C it returns (``stopped="interrupted"``) with the last complete
        epoch's checkpoint, which is intact on disk.

    Raises:
        PanoScanError: unknown config, not trainable, a run in ``out`` without ``resume`` (or ``resume``
            with nothing to resume, or of another method/config/dataset), a non-finite loss, or the dataset
            is unusable.
    """
    import torch

    from benchmark.training._epochs import (
        _early_result,
        _run_epochs,
        _setup_run,
        _write_final,
        train_state_path,
    )
    from panoscan.config import to_dict
    from panoscan.provenance import utc_now

    opts = options or TrainOptions()
    name, cls, trainer = get_trainer(method)
    cfg = _training_config(name, trainer, config, opts, overrides)

    dist_env = _Dist(opts.device)
    try:
        if opts.threads is not None:
            torch.set_num_threads(int(opts.threads))
        device = torch.device(dist_env.device)
        run_dir = Path(out)
        from benchmark.training.data import training_data

        data = training_data(data_dir)
        ask = {"method": name, "method_version": str(getattr(cls, "version", "1")), "config_name": config,
               "config": to_dict(cfg), "dataset": data.identity, "seed": int(opts.seed),
               "world_size": dist_env.world}
        resumed = _check_resume(run_dir, train_state_path(run_dir), opts, dist_env.main, ask, data.identity)
        if dist_env.main:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "run.json").write_text(json.dumps({**ask, "options": dataclasses.asdict(opts),
                                                          "started": utc_now()}, indent=1, default=str))
        r = _setup_run(name, trainer, config, cfg, opts, dist_env, device, run_dir, ask, data.identity,
                       data.root, resumed)
        stopped = _run_epochs(r)
        if stopped == "interrupted" or not r.history:
            return _early_result(r, stopped)
        return _write_final(r, stopped)
    finally:
        dist_env.close()
