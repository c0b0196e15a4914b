"""One command for the committed ``cpu`` checkpoint: generate the training scenes, train, install the weights.

    python -m baselines.e2vid.make_weights [--data DIR] [--run DIR] [--n 32] [--max-hours 0.75]

1. ``panoscan generate --preset quick --n N --test 4 --val 0.1 --seed 2 --frames --workers 1`` into
   ``--data`` (skipped scene by scene when complete: generate resumes); seed 2 is disjoint from the shared
   evaluation set (quick20, seed 0) and the E2Pano training set (seed 1). Scenes 0-3 (the test split) are
   held out for the per-frame evaluation.
2. ``run_training("e2vid-stitch", data, run, config="cpu")`` with one torch thread, for at most
   ``--max-hours`` of wall time (the CPU is shared).
3. Copy the run's checkpoint to ``baselines/e2vid/weights/e2vid_cpu.safetensors`` + ``.json`` (the
   plugins' default).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    """Run the three steps; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/e2vid_train")
    ap.add_argument("--run", default="runs/e2vid_cpu")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--max-hours", type=float, default=0.75)
    ap.add_argument("--no-generate", action="store_true", help="use --data as it is")
    ap.add_argument("--cache", default=None, help="share a scene cache folder (symlinked as RUN/cache)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training config override")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args(argv)

    if not args.no_generate:
        cmd = [sys.executable, "-m", "panoscan", "generate", "--out", args.data, "--preset", "quick",
               "--n", str(args.n), "--test", "4", "--val", "0.1", "--seed", "2", "--frames", "--workers", "1"]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)

    import torch

    from benchmark.training import TrainOptions, run_training

    torch.set_num_threads(1)
    run = Path(args.run)
    if args.cache:
        run.mkdir(parents=True, exist_ok=True)
        link = run / "cache"
        if not link.exists():
            link.symlink_to(Path(args.cache).resolve())
    overrides = dict(kv.split("=", 1) for kv in args.set)
    res = run_training("e2vid-stitch", args.data, run, config=args.config, overrides=overrides or None,
                       options=TrainOptions(threads=1, max_hours=args.max_hours, progress=False,
                                            resume=args.resume))
    print(f"training stopped ({res.stopped}) after {res.epoch} epochs: {res.checkpoint}", flush=True)
    if res.checkpoint is None:
        return 1
    dst = Path(__file__).resolve().parent / "weights" / f"e2vid_{args.config}.safetensors"
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(res.checkpoint, dst)
    shutil.copyfile(res.checkpoint.with_suffix(".json"), dst.with_suffix(".json"))
    print(f"installed {dst}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
