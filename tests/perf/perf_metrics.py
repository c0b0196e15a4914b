"""Image-metric cost per 512 x 1024 panorama, and every reference comparison (our value vs the reference).

Times PSNR, SSIM, LPIPS (CPU, ``--threads`` torch threads) and BRISQUE (full image and
``brisque_panorama`` on a 50-degree band mask) on a smooth random 512 x 1024 luma panorama and a noisy
prediction; the median of ``--repeat`` runs after one warm-up (LPIPS' first call loads the weights).
Then prints the reference table of REFERENCES.md section 2 beside our values when ``../shared/data`` is
there. The weights must be installed (``make weights``).

    .venv/bin/python tests/perf/perf_metrics.py [--threads 1] [--repeat 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from panoscan.provenance import provenance  # noqa: E402

REF = {  # REFERENCES.md section 2 (pyiqa's table on tid2013 dist vs ref, RGB; the LPIPS triplet)
    "psnr": (21.11, 20.99, 27.01, 23.30, 21.62),
    "ssim": (0.6993, 0.9978, 0.9989, 0.9669, 0.6519),
    "lpips": (0.7237, 0.2572, 0.0508, 0.0520, 0.4253),
    "brisque": (94.6421, -0.1076, 0.9929, 5.3583, 72.2617),
}
TID = ("I03", "I04", "I06", "I08", "I19")


def _time(fn, repeat: int) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _references(shared: Path) -> list[dict]:
    import cv2
    import skimage.data

    from benchmark.metrics import brisque, lpips, psnr, ssim

    rows = []
    base = shared / "reference" / "tid2013"
    for i, name in enumerate(TID):
        ref = cv2.imread(str(base / "ref" / f"{name}.bmp"))[:, :, ::-1] / 255.0
        dist = cv2.imread(str(base / "dist" / f"{name}.bmp"))[:, :, ::-1] / 255.0
        ours = {"psnr": psnr(dist, ref), "ssim": ssim(dist, ref), "lpips": lpips(dist, ref),
                "brisque": brisque(dist)}
        for m, v in ours.items():
            rows.append({"case": f"tid2013 {name}", "metric": m, "ours": v, "reference": REF[m][i]})
    lp = shared / "reference" / "lpips"
    r, p0, p1 = (cv2.imread(str(lp / f"{n}.png"))[:, :, ::-1] / 255.0 for n in ("ex_ref", "ex_p0", "ex_p1"))
    rows.append({"case": "lpips ex_p0", "metric": "lpips", "ours": lpips(p0, r), "reference": 0.722})
    rows.append({"case": "lpips ex_p1", "metric": "lpips", "ours": lpips(p1, r), "reference": 0.138})
    rows.append({"case": "skimage camera", "metric": "brisque", "ours": brisque(skimage.data.camera() / 255.0),
                 "reference": -7.3})
    return rows


def main() -> int:
    """Run the measurements and print them."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import torch
    from scipy import ndimage

    from benchmark.metrics import lpips, psnr, ssim
    from benchmark.metrics.brisque_live import brisque, brisque_panorama

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    gt = ndimage.gaussian_filter(rng.random((512, 1024)), 2.0)
    gt = (gt - gt.min()) / (gt.max() - gt.min())
    pred = np.clip(gt + rng.normal(0, 0.05, gt.shape), 0, 1).astype(np.float32)
    band = np.zeros(gt.shape, bool)
    band[185:327, :] = True  # +-25 degrees of latitude
    timings = {
        "psnr": _time(lambda: psnr(pred, gt, band), args.repeat),
        "ssim": _time(lambda: ssim(pred, gt, band), args.repeat),
        "lpips": _time(lambda: lpips(pred, gt), args.repeat),
        "lpips_masked": _time(lambda: lpips(pred, gt, band), args.repeat),
        "brisque": _time(lambda: brisque(pred), args.repeat),
        "brisque_panorama": _time(lambda: brisque_panorama(pred, band), args.repeat),
    }
    print(f"per 512 x 1024 luma image (median of {args.repeat}, torch threads {args.threads}):")
    for k, v in timings.items():
        print(f"  {k:18s} {v * 1000:8.1f} ms")
    out = {"timings_s": timings, "threads": args.threads, "provenance": provenance()}
    shared = Path(__file__).resolve().parents[3] / "shared" / "data"
    if (shared / "reference" / "tid2013").is_dir():
        rows = _references(shared)
        print("\nreference comparisons:")
        print(f"  {'case':16s} {'metric':8s} {'ours':>10s} {'reference':>10s} {'diff':>8s}")
        for r in rows:
            print(f"  {r['case']:16s} {r['metric']:8s} {r['ours']:10.4f} {r['reference']:10.4f} "
                  f"{r['ours'] - r['reference']:+8.4f}")
        out["references"] = rows
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
