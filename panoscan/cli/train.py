"""Train a learned method on a dataset folder's train split (validating on its val split every epoch).

``panoscan train METHOD --data DIR --out RUN_DIR [--config NAME] [--epochs N] [--resume] [--device cpu|cuda]
[--threads K] [--seed S] [--max-hours H] [--bf16] [--arg KEY=VALUE]`` runs the generic loop of
:mod:`benchmark.training` with the method's own trainer (its class's ``trainer()``). The run folder gets
``log.csv``, ``curves.png``, a checkpoint per epoch and ``final.safetensors`` + ``final.json``; pass that
file to the benchmark with ``panoscan bench --method METHOD --method-arg checkpoint=RUN_DIR/final.safetensors``.
Ctrl-C leaves the last complete epoch's checkpoint (exit 130); ``--resume`` continues exactly from it.
The same command under ``torchrun --nproc-per-node K`` trains with DistributedDataParallel (``--config``'s
batch size is the global batch).

  panoscan train cnn-small --data data/quick --out runs/cnn --config cpu --threads 2
  torchrun --nproc-per-node 2 -m panoscan train cnn-small --data data/quick --out runs/cnn2
"""

from __future__ import annotations

import argparse

from panoscan.cli._out import emit, say

NAME = "train"
HELP = "train a learned method (checkpoints, resume, torchrun)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan train``."""
    p.add_argument("method", metavar="METHOD", help="a learned method (its class has trainer())")
    p.add_argument("--data", required=True, help="dataset folder with train and val splits")
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.csv, curves.png)")
    p.add_argument("--config", default="cpu", help="the method's training config name (default cpu)")
    p.add_argument("--epochs", type=int, default=None, help="override the config's epochs")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last epoch")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per process")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and sample order (default 0)")
    p.add_argument("--max-hours", type=float, default=None, help="stop at an epoch boundary within this time")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (CPU or CUDA)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--keep", type=int, default=2, help="per-epoch checkpoints kept (default 2)")
    p.add_argument("--arg", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field of the training config (repeatable)")


def run(args: argparse.Namespace) -> int:
    """Train; 0 when done or stopped by --max-hours, 130 when interrupted."""
    from benchmark.training import TrainOptions, run_training
    from panoscan.config import parse_overrides

    opts = TrainOptions(epochs=args.epochs, resume=args.resume, device=args.device, threads=args.threads,
                        seed=args.seed, max_hours=args.max_hours, bf16=args.bf16, num_workers=args.workers,
                        keep=args.keep, progress=not (args.quiet or args.json))
    res = run_training(args.method, args.data, args.out, config=args.config, options=opts,
                       overrides=parse_overrides(args.arg))
    last = res.history[-1] if res.history else {}
    say(args, f"{res.stopped}: {res.epoch} epoch(s); checkpoint {res.checkpoint} (sha256 {str(res.sha256)[:12]})"
              + (f"; val PSNR {last.get('val_psnr', float('nan')):.2f} dB" if last else ""))
    emit(args, {"stopped": res.stopped, "epoch": res.epoch, "checkpoint": str(res.checkpoint) if res.checkpoint
                else None, "sha256": res.sha256, "run_dir": str(res.run_dir), "history": res.history})
    return 130 if res.stopped == "interrupted" else 0
