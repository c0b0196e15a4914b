"""E2Pano ablation (the paper's Table 2 rows, plus the beyond-paper parts): same data, same budget each.

Rows (each trained from scratch with ``panoscan train``'s loop, :func:`benchmark.training.run_training`, on
the dataset's train split for the same wall-clock budget and scored on its val split with the loop's masked
PSNR / SSIM at the map resolution):

    baseline        L1 only, no enhancement module
    + edge          L1 + 0.5 Sobel edge
    + freq          L1 + 0.3 frequency
    + enh           L1 + the enhancement module
    full            L1 + 0.5 edge + 0.3 frequency + enhancement (the cpu config)
    full - aux      full without the physics / coverage / log-count inputs of the head (beyond paper)
    full - unet     full with the small two-level full-resolution head instead of the U-Net head (beyond paper)
    full - skip     full with the paper's head (un-patch + 1x1 conv), no full-resolution head (beyond paper)

    .venv/bin/python tests/perf/ablation_e2pano.py DATA OUT --minutes 4 [--rows baseline full ...]

Writes OUT/ablation.md (the table) and OUT/ablation.json; each row's run folder is OUT/<row>/.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROWS: dict[str, dict[str, object]] = {
    "baseline": {"w_edge": 0.0, "w_freq": 0.0, "enhance": False},
    "+ edge": {"w_edge": 0.5, "w_freq": 0.0, "enhance": False},
    "+ freq": {"w_edge": 0.0, "w_freq": 0.3, "enhance": False},
    "+ enh": {"w_edge": 0.0, "w_freq": 0.0, "enhance": True},
    "full": {},
    "full - aux": {"aux_channels": 0},
    "full - unet": {"unet_levels": 0},
    "full - skip": {"aux_channels": 0, "skip_head": False, "unet_levels": 0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data")
    ap.add_argument("out")
    ap.add_argument("--minutes", type=float, default=4.0, help="training budget of each row (wall clock)")
    ap.add_argument("--rows", nargs="+", default=list(ROWS))
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=["repeats=1", "warmup_epochs=0", "epochs=1000"],
                    help="overrides shared by every row")
    args = ap.parse_args()

    from baselines.e2pano.plugin import E2Pano
    from benchmark.training import TrainOptions, run_training

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shared = dict(s.split("=", 1) for s in args.set)
    results = []
    for row in args.rows:
        over = {**shared, **{k: str(v) for k, v in ROWS[row].items()}}
        run_dir = out / row.replace(" ", "").replace("+", "plus_").replace("-", "minus_")
        t0 = time.perf_counter()
        res = run_training(E2Pano, args.data, run_dir, config=args.config, overrides=over,
                           options=TrainOptions(threads=args.threads, progress=False, max_hours=args.minutes / 60))
        last = res.history[-1] if res.history else {}
        best = max(res.history, key=lambda r: r.get("val_psnr", -1)) if res.history else {}
        results.append({"row": row, "overrides": over, "epochs": res.epoch, "steps": last.get("step"),
                        "wall_s": time.perf_counter() - t0, "val_psnr": last.get("val_psnr"),
                        "val_ssim": last.get("val_ssim"), "best_val_psnr": best.get("val_psnr"),
                        "alpha": last.get("alpha")})
        print(json.dumps(results[-1]), flush=True)
    (out / "ablation.json").write_text(json.dumps(results, indent=1))
    lines = [f"E2Pano ablation: {args.minutes:g} min of training per row on {args.data} (train split), "
             "scored on its val split (masked, map resolution)", "",
             "| configuration | epochs | steps | val PSNR (dB) | val SSIM | best val PSNR | alpha |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        a = "-" if r["alpha"] is None else f"{r['alpha']:.3f}"
        lines.append(f"| {r['row']} | {r['epochs']} | {r['steps']} | {r['val_psnr']:.2f} | {r['val_ssim']:.4f} | "
                     f"{r['best_val_psnr']:.2f} | {a} |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
