"""Cost and quality of the procedural source: time per family at 512 x 1024 and 2048 x 4096, PSNR vs a reference.

Run (2 threads; the shared machine is contended, so rerun for final numbers):

    .venv/bin/python tests/perf/perf_procedural.py [--height 2048] [--ref-spp 256] [--families street,park,room]

For each family it renders world (index, seed) with the default :class:`ProceduralConfig` at 512 rows and at
``--height`` rows (wall seconds and per-stage seconds), and at 512 x 1024 two independent references of the
same light model (no filtering, no upsampling, ``ref-spp / 2`` samples each). PSNR is computed on
display-referred values (``(rgb / y_white) ** (1 / 2.2)`` clipped to [0, 1], ``y_white`` = 99.5th
percentile of the reference luminance) against the mean of the two references, and "corrected" for the
reference's own noise: ``MSE(x, truth) ~= MSE(x, ref) - MSE(ref_a, ref_b) / 4``. The raw render (one
render at ``spp``, no filter) is listed as the noisy baseline.

Peak memory: ``--rss`` (default on) renders one ``--height`` panorama per family in a fresh subprocess and
reports its peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, whole process: Python,
Mitsuba, LLVM and the render), the number a ``generate`` worker's memory budget is about.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

_W = np.array([0.2126, 0.7152, 0.0722], np.float32)


def _display(rgb: np.ndarray, y_white: float) -> np.ndarray:
    return np.clip(np.asarray(rgb, np.float32) / y_white, 0.0, 1.0) ** (1 / 2.2)


def psnr(x: np.ndarray, ref_a: np.ndarray, ref_b: np.ndarray) -> tuple[float, float]:
    """(PSNR vs the mean of two references, PSNR corrected for the references' noise), display-referred."""
    ref = 0.5 * (ref_a + ref_b)
    yw = float(np.percentile(ref @ _W, 99.5))
    d = _display(ref, yw)
    mse = float(np.mean((_display(x, yw) - d) ** 2))
    noise = float(np.mean((_display(ref_a, yw) - _display(ref_b, yw)) ** 2)) / 4
    return 10 * np.log10(1 / mse), 10 * np.log10(1 / max(mse - noise, 1e-12))


def _child_peak_rss(height: int, family: str, index: int, seed: int, threads: int) -> None:
    """Render one panorama and print this process's peak RSS (MiB) and wall seconds as JSON."""
    import resource

    import drjit as dr
    import numba

    from renderers.procedural import ProceduralSource

    dr.set_thread_count(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    t = time.perf_counter()
    ProceduralSource(height=height).panorama(index, seed, family=family)
    print(json.dumps({"peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                      "s": round(time.perf_counter() - t, 2)}))


def peak_rss(height: int, family: str, index: int, seed: int, threads: int) -> dict:
    """Peak RSS (MiB) and seconds of one panorama rendered in a fresh subprocess."""
    out = subprocess.run([sys.executable, __file__, "--child-rss", str(height), "--families", family,
                          "--index", str(index), "--seed", str(seed), "--threads", str(threads)],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    """Print the table (and ``--json`` rows)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--height", type=int, default=2048, help="the large size to time")
    ap.add_argument("--ref-spp", type=int, default=256, help="samples of the reference (two halves); 0 skips")
    ap.add_argument("--families", default="street,park,room")
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rss", action=argparse.BooleanOptionalAction, default=True,
                    help="peak RSS of one --height panorama per family (fresh subprocess)")
    ap.add_argument("--child-rss", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_rss:
        _child_peak_rss(args.child_rss, args.families, args.index, args.seed, args.threads)
        return

    import drjit as dr
    import numba

    from renderers.procedural import ProceduralSource
    from renderers.procedural.render import render_world

    dr.set_thread_count(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    rows = []
    for fam in args.families.split(","):
        row: dict = {"family": fam}
        for h in (512, args.height):
            src = ProceduralSource(height=h)
            if h == 512 and not rows:
                src.panorama(args.index, args.seed, family=fam)  # warm the JIT caches once per process
            t = time.perf_counter()
            pano = src.panorama(args.index, args.seed, family=fam)
            row[f"s_{h}"] = round(time.perf_counter() - t, 2)
            row[f"stages_{h}"] = {k: round(v, 2) for k, v in src.last_timings.items()}
            if h == 512:
                ours = pano.rgb
                world = src.world(args.index, args.seed, family=fam)
                seed = int(world.params["render_seed"])
                spp = max(src.config.spp, src.config.lighting_spp)  # what one render at 512 rows uses
                src_512_density = src.config.px_per_m
        if args.rss:
            r = peak_rss(args.height, fam, args.index, args.seed, args.threads)
            row[f"peak_rss_mib_{args.height}"], row[f"s_{args.height}_fresh_process"] = r["peak_rss_mib"], r["s"]
        if args.ref_spp:
            t = time.perf_counter()
            refs = [render_world(world, height=512, spp=args.ref_spp // 2, max_depth=src.config.max_depth,
                                 seed=s, lighting_scale=1, denoise=False)[0] for s in (seed + 1, seed + 2)]
            row["s_reference"] = round(time.perf_counter() - t, 2)
            raw = render_world(world, height=512, spp=spp, max_depth=src.config.max_depth, seed=seed,
                               lighting_scale=1, denoise=False)[0]
            row["psnr_db"], row["psnr_corrected_db"] = (round(v, 2) for v in psnr(ours, *refs))
            row["psnr_raw_db"], row["psnr_raw_corrected_db"] = (round(v, 2) for v in psnr(raw, *refs))
            # the large default pipeline (lighting at 512 rows, filtered and upsampled), area-reduced to 512 rows;
            # same texel density as the 512-row reference so that the textures match
            import cv2

            big = ProceduralSource(height=args.height, texel_density=src_512_density).panorama(
                args.index, args.seed, family=fam).rgb
            small = cv2.resize(big, (1024, 512), interpolation=cv2.INTER_AREA)
            row[f"psnr_{args.height}_at_512_db"], row[f"psnr_{args.height}_at_512_corrected_db"] = (
                round(v, 2) for v in psnr(small, *refs))
            row["psnr_ref_a_vs_b_db"] = round(float(10 * np.log10(1 / np.mean(
                (_display(refs[0], float(np.percentile(refs[0] @ _W, 99.5))) -
                 _display(refs[1], float(np.percentile(refs[0] @ _W, 99.5)))) ** 2))), 2)
        rows.append(row)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{fam:7s} 512x1024 {row['s_512']:6.1f} s   {args.height}x{2 * args.height} "
                  f"{row[f's_{args.height}']:6.1f} s {row[f'stages_{args.height}']}", flush=True)
            if args.rss:
                print(f"        peak RSS of one {args.height}-row panorama (fresh process): "
                      f"{row[f'peak_rss_mib_{args.height}']:.0f} MiB "
                      f"({row[f's_{args.height}_fresh_process']:.1f} s)", flush=True)
            if args.ref_spp:
                print(f"        PSNR@512 vs {args.ref_spp}-spp ref: {row['psnr_db']:.2f} dB "
                      f"(noise-corrected {row['psnr_corrected_db']:.2f}); raw {spp} spp "
                      f"{row['psnr_raw_db']:.2f} ({row['psnr_raw_corrected_db']:.2f}); "
                      f"ref a vs b {row['psnr_ref_a_vs_b_db']:.2f}", flush=True)
                print(f"        PSNR of {args.height} rows area-reduced to 512: "
                      f"{row[f'psnr_{args.height}_at_512_db']:.2f} dB "
                      f"(noise-corrected {row[f'psnr_{args.height}_at_512_corrected_db']:.2f})", flush=True)


if __name__ == "__main__":
    main()
