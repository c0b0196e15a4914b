"""Per-frame quality on held-out scenes (EVREAL's protocol): MSE / SSIM / LPIPS of reconstructed frames.

For each scene stored with ``--frames``, the network runs from a zero state over the windows between every
``stride``-th stored frame (the training targets' layout), and each reconstruction after ``skip`` frames is
scored against its display-referred target (binned as in training) with the benchmark's metric functions
(SSIM and LPIPS-Alex from :mod:`benchmark.metrics`; MSE on [0, 1] values). Prints a JSON summary per scene
and the mean.

    python -m baselines.e2vid.evaluate_frames SCENE.h5 [...] [--checkpoint PATH] [--stride 4] [--skip 8]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def evaluate_scene(path: Path, model: Any, *, bin_factor: int, stride: int, skip: int,
                   max_frames: int) -> dict[str, Any]:
    """Per-frame metrics of one scene (see the module docstring)."""
    import torch

    from baselines.e2vid.train import scene_arrays
    from baselines.e2vid.voxel import voxel_grid
    from benchmark.metrics import lpips, ssim

    a = scene_arrays(path, bin_factor)
    n, h, w = a["targets"].shape
    idx = np.arange(0, n, stride)[: max_frames + 1]
    bounds = np.searchsorted(a["t"], a["t_frames"][idx], side="right")
    ev_dtype = np.dtype([("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8)])
    states = None
    rows = []
    with torch.inference_mode():
        for m in range(len(idx) - 1):
            i0, i1 = bounds[m], bounds[m + 1]
            ev = np.zeros(i1 - i0, ev_dtype)
            for k in ("x", "y", "t", "p"):
                ev[k] = a[k][i0:i1]
            vox = voxel_grid(ev, model.cfg.num_bins, h, w)
            img, states = model(torch.from_numpy(vox)[None], states)
            if m < skip:
                continue
            pred = np.clip(img[0, 0].numpy(), 0, 1).astype(np.float64)
            gt = a["targets"][idx[m + 1]].astype(np.float64)
            rows.append((float(np.mean((pred - gt) ** 2)), ssim(pred, gt), lpips(pred, gt)))
    r = np.asarray(rows)
    return {"scene": path.stem, "frames": len(rows), "mse": float(r[:, 0].mean()), "ssim": float(r[:, 1].mean()),
            "lpips": float(r[:, 2].mean())}


def main(argv: list[str] | None = None) -> int:
    """Evaluate scenes and print JSON lines."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--skip", type=int, default=8)
    ap.add_argument("--max-frames", type=int, default=120)
    ap.add_argument("--bin-factor", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    from baselines.e2vid.checkpoint import load_model

    torch.set_num_threads(1)
    model, info = load_model(args.checkpoint or None)
    out = []
    for p in args.scenes:
        res = evaluate_scene(p, model, bin_factor=args.bin_factor, stride=args.stride, skip=args.skip,
                             max_frames=args.max_frames)
        out.append(res)
        print(json.dumps(res), flush=True)
    mean = {k: float(np.mean([r[k] for r in out])) for k in ("mse", "ssim", "lpips")}
    print(json.dumps({"mean": mean, "scenes": len(out), "checkpoint": info.get("path"),
                      "sha256": info.get("sha256", "")[:12]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
