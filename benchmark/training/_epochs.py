"""The epoch machinery of :func:`benchmark.training.loop.run_training`: setup, epochs, checkpoints, write-out.

Kept apart from :mod:`benchmark.training.loop` (the public :class:`~benchmark.training.loop.Trainer`
protocol, options and entry point), which imports this module when a run starts. Nothing here is public.
"""

from __future__ import annotations

import math
import random
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from benchmark.training.checkpoints import file_sha256, save_checkpoint, save_training_state
from benchmark.training.loop import TrainResult, _write_log, epoch_batches
from panoscan.errors import PanoScanError

if TYPE_CHECKING:
    from benchmark.training.loop import TrainOptions, _Dist

def _to_device(obj: Any, device: Any) -> Any:
    import torch

    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


def _rng_state() -> dict[str, Any]:
    import torch

    s = np.random.get_state()
    out = {"torch": torch.get_rng_state(), "numpy": (s[0], torch.from_numpy(np.asarray(s[1], dtype=np.int64)),
                                                     int(s[2]), int(s[3]), float(s[4])),
           "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def _set_rng_state(state: Mapping[str, Any]) -> None:
    import torch

    torch.set_rng_state(state["torch"].to(torch.uint8))
    s = state["numpy"]
    np.random.set_state((s[0], s[1].numpy().astype(np.uint32), int(s[2]), int(s[3]), float(s[4])))
    v, internal, gauss = state["python"]
    random.setstate((v, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.to(torch.uint8) for t in state["cuda"]])


def _fmt_s(sec: float) -> str:
    if not math.isfinite(sec):
        return "?"
    sec = int(round(sec))
    h, rem = divmod(sec, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def _validate(trainer: Any, model: Any, val_ds: Any, cfg: Any, device: Any, amp: Any) -> dict[str, float]:
    """Mean masked PSNR and SSIM of the val split with the benchmark's metric functions."""
    import torch

    from benchmark.metrics.full_reference import psnr, ssim

    bs = int(getattr(cfg, "val_batch_size", 0) or getattr(cfg, "batch_size", 1))
    loader = torch.utils.data.DataLoader(val_ds, batch_size=bs, shuffle=False)
    ps, ss = [], []
    was = model.training
    model.eval()
    with torch.no_grad():
        for batch in loader:
            with amp():
                pred, gt, mask = trainer.predict(model, _to_device(batch, device), cfg)
            pred = pred.detach().float().clamp(0, 1).cpu().numpy()
            gt = gt.detach().float().cpu().numpy()
            m = None if mask is None else mask.detach().cpu().numpy().astype(bool)
            for i in range(pred.shape[0]):
                mi = None if m is None else m[i, 0]
                if mi is not None and not mi.any():
                    continue
                ps.append(psnr(pred[i, 0], gt[i, 0], mi))
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ss.append(ssim(pred[i, 0], gt[i, 0], mi))
    model.train(was)
    fin = [p for p in ps if math.isfinite(p)]
    sfin = [s for s in ss if math.isfinite(s)]
    return {"val_psnr": float(np.mean(fin)) if fin else float("nan"),
            "val_ssim": float(np.mean(sfin)) if sfin else float("nan"), "val_n": len(ps)}


def train_state_path(run_dir: Path) -> Path:
    """Where a run folder keeps its resumable training state."""
    return run_dir / "checkpoints" / "train_state.safetensors"


def _prune(ckpt_dir: Path, keep: int) -> None:
    old = sorted(ckpt_dir.glob("epoch_*.safetensors"))[:-keep]
    for p in old:
        p.unlink(missing_ok=True)
        p.with_suffix(".json").unlink(missing_ok=True)


@dataclass
class _Run:
    """What the helpers of one :func:`~benchmark.training.loop.run_training` call share: its fixed setup and its growing state.

    One object instead of a dozen arguments per helper; ``history``, ``gstep``, ``last_ckpt``,
    ``last_sha`` and ``epoch_times`` change as epochs finish.
    """

    name: str
    trainer: Any
    cfg: Any
    opts: TrainOptions
    dist_env: _Dist
    device: Any
    run_dir: Path
    ask: dict[str, Any]
    train_ds: Any
    val_ds: Any
    model: Any
    net: Any
    opt: Any
    sched: Any
    steps: int
    sidecar_base: dict[str, Any]
    history: list[dict[str, Any]]
    epoch0: int = 0
    gstep: int = 0
    last_ckpt: Path | None = None
    last_sha: str | None = None
    epoch_times: list[float] = field(default_factory=list)

    @property
    def ckpt_dir(self) -> Path:
        """The run's ``checkpoints`` folder."""
        return self.run_dir / "checkpoints"

    @property
    def state_path(self) -> Path:
        """The resumable training state (:func:`train_state_path`)."""
        return train_state_path(self.run_dir)

    def amp(self) -> Any:
        """The autocast context of a forward pass (bf16 when ``opts.bf16``, otherwise a no-op)."""
        import torch

        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.opts.bf16)


def _setup_run(name: str, trainer: Any, config: str, cfg: Any, opts: TrainOptions,
               dist_env: _Dist, device: Any, run_dir: Path, ask: dict[str, Any], identity: Mapping[str, Any],
               data_root: Path, resumed: Any) -> _Run:
    """Seed, build the datasets, model, optimizer and scheduler, restore a resumed state, wrap for DDP.

    Process 0 builds the dataset caches first (the others wait at a barrier), so they are built once.
    """
    import torch

    from panoscan.provenance import git_hash, versions

    torch.manual_seed(opts.seed)
    np.random.seed(opts.seed % 2**32)
    random.seed(opts.seed)
    cache_dir = run_dir / "cache"
    if not dist_env.main:
        dist_env.barrier()  # process 0 builds the caches first
    train_ds, val_ds = trainer.datasets(data_root, cfg, cache_dir)
    if dist_env.main:
        dist_env.barrier()
    model = trainer.build_model(cfg).to(device)
    opt = trainer.optimizer(model, cfg)
    steps = len(train_ds) // cfg.batch_size
    if steps < 1:
        raise PanoScanError(f"{name}: {len(train_ds)} training samples make no batch of {cfg.batch_size}")
    sched = trainer.scheduler(opt, cfg, steps)
    history: list[dict[str, Any]] = []
    epoch0, gstep = 0, 0
    if resumed is not None:
        model.load_state_dict(resumed["model"])
        opt.load_state_dict(resumed["optimizer"])
        if sched is not None and resumed.get("scheduler") is not None:
            sched.load_state_dict(resumed["scheduler"])
        _set_rng_state(resumed["rng"])
        epoch0, gstep = int(resumed["epoch"]), int(resumed["global_step"])
        history = list(resumed["history"])
    net = model
    if dist_env.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    sidecar_base = {"method": name, "method_version": ask["method_version"], "config_name": config,
                    "train_config": ask["config"], "checkpoint_config": trainer.checkpoint_config(cfg),
                    "versions": versions(), "git": git_hash(), "dataset": identity,
                    "seed": int(opts.seed), "world_size": dist_env.world, "bf16": bool(opts.bf16)}
    r = _Run(name=name, trainer=trainer, cfg=cfg, opts=opts, dist_env=dist_env, device=device, run_dir=run_dir,
             ask=ask, train_ds=train_ds, val_ds=val_ds, model=model, net=net, opt=opt, sched=sched, steps=steps,
             sidecar_base=sidecar_base, history=history, epoch0=epoch0, gstep=gstep)
    if epoch0:
        cand = r.ckpt_dir / f"epoch_{epoch0:04d}.safetensors"
        r.last_ckpt = cand if cand.exists() else None
    return r


def _train_steps(r: _Run, epoch: int, t0: float, tqdm: Any) -> tuple[float, dict[str, float], int]:
    """One epoch's optimizer steps over its shuffled batches, with the progress bar on process 0.

    Returns:
        The summed loss, the summed loss parts by name, and the number of steps, for the epoch's means.

    Raises:
        PanoScanError: a non-finite loss (naming the last complete checkpoint).
    """
    import torch

    cfg, opts, dist_env = r.cfg, r.opts, r.dist_env
    grad_clip = getattr(cfg, "grad_clip", None)
    show = opts.progress and dist_env.main
    batches = epoch_batches(len(r.train_ds), cfg.batch_size, opts.seed, epoch, dist_env.rank, dist_env.world)
    loader = torch.utils.data.DataLoader(r.train_ds, batch_sampler=batches, num_workers=opts.num_workers)
    r.net.train()
    tot, parts_sum, n = 0.0, {}, 0
    remaining = cfg.epochs - epoch
    bar = tqdm(loader, total=r.steps, desc=f"epoch {epoch}/{cfg.epochs}", disable=not show,
               unit="step", leave=False, file=sys.stderr, dynamic_ncols=True)
    for batch in bar:
        batch = _to_device(batch, r.device)
        with r.amp():
            loss, parts = r.trainer.loss(r.net, batch, cfg)
        if not torch.isfinite(loss.detach()):
            raise PanoScanError(f"{r.name}: the loss is {float(loss)} at epoch {epoch}, step {n + 1}; "
                                f"stopped (the last complete checkpoint is {r.last_ckpt})")
        r.opt.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(r.model.parameters(), float(grad_clip))
        r.opt.step()
        if r.sched is not None:
            r.sched.step()
        r.gstep += 1
        n += 1
        tot += float(loss.detach())
        for k, v in (parts or {}).items():
            parts_sum[k] = parts_sum.get(k, 0.0) + float(v)
        if show:
            el = time.perf_counter() - t0
            per_step = el / n
            eta = per_step * (r.steps - n) + per_step * r.steps * remaining
            bar.set_postfix_str(f"loss {tot / n:.4g} ETA {_fmt_s(eta)}")
    bar.close()
    return tot, parts_sum, n


def _epoch_row(r: _Run, epoch: int, t0: float, tot: float, parts_sum: Mapping[str, float], n: int
               ) -> dict[str, Any]:
    """The epoch's ``log.csv`` row: loss means over processes, validation (process 0), lr and speed."""
    means = r.dist_env.mean([tot / n] + [parts_sum[k] / n for k in sorted(parts_sum)])
    row: dict[str, Any] = {"epoch": epoch, "step": r.gstep, "loss": means[0]}
    row.update({k: v for k, v in zip(sorted(parts_sum), means[1:])})
    train_s = time.perf_counter() - t0
    if r.dist_env.main:
        row.update(_validate(r.trainer, r.model, r.val_ds, r.cfg, r.device, r.amp))
    row.update({"lr": float(r.opt.param_groups[0]["lr"]), "epoch_s": time.perf_counter() - t0,
                "steps_per_s": n / train_s if train_s > 0 else float("nan")})
    return row


def _save_epoch(r: _Run, epoch: int, row: Mapping[str, Any], t0: float, t_start: float) -> None:
    """On process 0: the epoch's checkpoint, the resumable training state, the log and a summary line.

    Every process records the epoch's duration (the ``max_hours`` check needs it).
    """
    from panoscan.provenance import utc_now

    if not r.dist_env.main:
        r.epoch_times.append(time.perf_counter() - t0)
        return
    cfg = r.cfg
    side = {**r.sidecar_base, "epoch": epoch, "epochs": cfg.epochs,
            "val": {"psnr": row.get("val_psnr"), "ssim": row.get("val_ssim")}, "created": utc_now()}
    path = r.ckpt_dir / f"epoch_{epoch:04d}.safetensors"
    sha = save_checkpoint(path, r.model.state_dict(), side)
    state = {"model": r.model.state_dict(), "optimizer": r.opt.state_dict(),
             "scheduler": None if r.sched is None else r.sched.state_dict(), "rng": _rng_state(),
             "epoch": epoch, "global_step": r.gstep, "history": r.history}
    save_training_state(r.state_path, state, {"run": r.ask, "checkpoint": path.name, "checkpoint_sha256": sha})
    r.last_ckpt, r.last_sha = path, sha
    _prune(r.ckpt_dir, r.opts.keep)
    _write_log(r.history, r.run_dir)
    r.epoch_times.append(time.perf_counter() - t0)
    el = time.perf_counter() - t_start
    eta = float(np.mean(r.epoch_times)) * (cfg.epochs - epoch)
    print(f"epoch {epoch}/{cfg.epochs}  loss {row['loss']:.5g}  val PSNR {row['val_psnr']:.2f} dB"
          f"  SSIM {row['val_ssim']:.4f}  ({row['epoch_s']:.1f} s, {row['steps_per_s']:.2f} "
          f"steps/s, elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)})", file=sys.stderr, flush=True)


def _run_epochs(r: _Run) -> str:
    """The epochs from the one after ``r.epoch0``; stops at the end, after ``max_hours`` or on Ctrl-C.

    Returns:
        How it stopped: ``done``, ``max_hours`` or ``interrupted``.
    """
    cfg, opts, dist_env = r.cfg, r.opts, r.dist_env
    t_start = time.perf_counter()
    stopped = "done"
    try:
        from tqdm import tqdm

        for epoch in range(r.epoch0 + 1, cfg.epochs + 1):
            t0 = time.perf_counter()
            tot, parts_sum, n = _train_steps(r, epoch, t0, tqdm)
            row = _epoch_row(r, epoch, t0, tot, parts_sum, n)
            r.history.append(row)
            _save_epoch(r, epoch, row, t0, t_start)
            dist_env.barrier()
            if opts.max_hours is not None and epoch < cfg.epochs:
                el = time.perf_counter() - t_start
                if dist_env.any(el + r.epoch_times[-1] > opts.max_hours * 3600):
                    stopped = "max_hours"
                    break
    except KeyboardInterrupt:
        stopped = "interrupted"
        if dist_env.main:
            print(f"interrupted: the last complete checkpoint is {r.last_ckpt or 'none (no epoch finished)'}",
                  file=sys.stderr, flush=True)
    return stopped


def _early_result(r: _Run, stopped: str) -> TrainResult:
    """The result of a run with no final write-out (interrupted, or no epoch run): the last epoch's checkpoint."""
    sha = None
    if r.last_ckpt is not None and r.last_ckpt.exists():
        sha = r.last_sha or file_sha256(r.last_ckpt)
    return TrainResult(r.run_dir, r.last_ckpt, sha, int(r.history[-1]["epoch"]) if r.history else 0, stopped,
                       r.history)


def _write_final(r: _Run, stopped: str) -> TrainResult:
    """Process 0 writes ``final.safetensors`` (with the history in its sidecar); every process returns it."""
    from panoscan.provenance import utc_now

    final = r.run_dir / "final.safetensors"
    fsha = None
    if r.dist_env.main:
        last = r.history[-1]
        side = {**r.sidecar_base, "epoch": int(last["epoch"]), "epochs": r.cfg.epochs, "stopped": stopped,
                "val": {"psnr": last.get("val_psnr"), "ssim": last.get("val_ssim")},
                "history": [{k: h.get(k) for k in ("epoch", "loss", "val_psnr", "val_ssim")} for h in r.history],
                "created": utc_now()}
        fsha = save_checkpoint(final, r.model.state_dict(), side)
    r.dist_env.barrier()
    if fsha is None:
        fsha = file_sha256(final)
    return TrainResult(r.run_dir, final, fsha, int(r.history[-1]["epoch"]), stopped, r.history)
