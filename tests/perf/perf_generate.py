"""Cost of one `paper`-preset scene: per-stage seconds on one core, events, bytes/event, peak memory.

Runs the real pipeline (procedural world by default, dvxplorer, one full 360-degree yaw sweep at 20 deg/s,
threshold diversity) in a child process limited to one thread, and projects the cost of 4370 scenes on this
machine and per 100 cores. A baseline in the same run: the same scene with the synthetic source (no Mitsuba),
which separates the panorama's cost from the scan's. ``--max-px A B ...`` runs the scene at each frame spacing
(the preset's when not given), one after the other in the same run, so they compare as ratios.

Each child starts with an empty Dr.Jit kernel cache (a fresh ``HOME``), as a dataset run meets every new
world: the world's kernel builds count in "source". ``--warm-kernels`` keeps this user's cache instead
(then a world rendered before costs less than a new one). ``--scenes 0 1 2`` measures several scenes (each
its own world, family and parameter draw) and prints their mean, the figure to project from.

    .venv/bin/python tests/perf/perf_generate.py [--source procedural|synthetic|folder:PATH] [--speed 20]
        [--max-px 1 0.5] [--scenes 0 1 2] [--warm-kernels] [--no-baseline]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, resource, sys, time
from panoscan.pipeline.execution import limit_threads
limit_threads(1)
from panoscan.pipeline.generate import preset_config, make_scene
args = json.loads(sys.argv[1])
extra = {"max_px": args["max_px"]} if args["max_px"] is not None else {}
cfg = preset_config("paper", n=1, n_test=0, scan="yaw-sweep", source=args["source"],
                    source_config=args["source_config"], **extra,
                    scan_overrides={"speed_dps": [args["speed"], args["speed"]], "yaw_extent_deg": [360, 360]})
t0 = time.perf_counter(); c0 = time.process_time()
rec = make_scene(cfg, args["index"], args["out"])
rec["wall_s"] = time.perf_counter() - t0
rec["cpu_s"] = time.process_time() - c0
rec["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(rec))
"""


def run_one(source: str, source_config: dict, speed: float, max_px: float | None = None, index: int = 0,
            warm_kernels: bool = False) -> dict:
    """Scene ``index`` in a fresh single-threaded process (``max_px`` None: the preset's)."""
    with tempfile.TemporaryDirectory(prefix="perf-generate-") as tmp:
        env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        if not warm_kernels:  # Dr.Jit keeps its kernel cache in $HOME/.drjit: an empty one, as for a new world
            os.mkdir(os.path.join(tmp, "home"))
            env["HOME"] = os.path.join(tmp, "home")
        arg = json.dumps({"source": source, "source_config": source_config, "speed": speed, "max_px": max_px,
                          "out": os.path.join(tmp, "out"), "index": index})
        out = subprocess.run([sys.executable, "-c", CHILD, arg], env=env, capture_output=True, text=True)
        if out.returncode:
            raise SystemExit(out.stderr[-3000:])
        return json.loads(out.stdout.strip().splitlines()[-1])


def projection(seconds: float) -> str:
    """What ``seconds`` a scene come to for the paper's 4370 scenes."""
    return (f"projected 4370 scenes: {4370 * seconds / 3600:.1f} h on 1 core, {4370 * seconds / 2 / 3600:.1f} h on "
            f"this 2-core machine, {4370 * seconds / 100 / 3600:.2f} h per 100 cores")


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", default="procedural")
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--max-px", type=float, nargs="+", default=[None], help="frame spacings to run (preset's: none)")
    ap.add_argument("--scenes", type=int, nargs="+", default=[0], help="scene indices (their mean is printed)")
    ap.add_argument("--warm-kernels", action="store_true", help="keep this user's Dr.Jit kernel cache")
    ap.add_argument("--no-baseline", action="store_true")
    a = ap.parse_args()
    runs = {}
    groups: dict[float | None, list[dict]] = {}
    if not a.no_baseline:
        runs["synthetic 2048x4096 (baseline)"] = run_one("synthetic", {"height": 2048}, a.speed,
                                                         warm_kernels=a.warm_kernels)
    for mp in a.max_px:
        for i in a.scenes:
            label = ("" if mp is None else f", max_px {mp:g}") + (f", scene {i}" if a.scenes != [0] else "")
            rec = runs[f"{a.source} (paper{label})"] = run_one(a.source, {}, a.speed, mp, i, a.warm_kernels)
            groups.setdefault(mp, []).append(rec)
    for name, r in runs.items():
        print(f"== {name}")
        print(f"  frames {r['frames']}, events {r['events'] / 1e6:.2f} M, file {r['bytes'] / 1e6:.1f} MB "
              f"({r['bytes'] / max(r['events'], 1):.2f} B/event), scan {r['duration_us'] / 1e6:.1f} s")
        total = sum(r["timings"].values())
        for k, v in sorted(r["timings"].items(), key=lambda kv: -kv[1]):
            print(f"  {k:10s} {v:8.2f} s  {100 * v / total:5.1f} %  {1e3 * v / max(r['frames'], 1):7.3f} ms/frame"
                  f"  {1e9 * v / max(r['events'], 1):7.1f} ns/event")
        print(f"  wall {r['wall_s']:.1f} s, cpu {r['cpu_s']:.1f} s (one thread), peak RSS {r['peak_rss_mib']:.0f} MiB")
        print(f"  {projection(r['wall_s'])}")
    if len(a.scenes) > 1:
        for mp, group in groups.items():
            keys = sorted({k for r in group for k in r["timings"]})
            mean = {k: sum(r["timings"].get(k, 0.0) for r in group) / len(group) for k in keys}
            cpu = sum(r["cpu_s"] for r in group) / len(group)
            label = "" if mp is None else f" at max_px {mp:g}"
            print(f"== mean of scenes {a.scenes}{label}: " + ", ".join(f"{k} {v:.1f} s" for k, v in
                                                                     sorted(mean.items(), key=lambda kv: -kv[1])))
            print(f"  cpu {cpu:.1f} s, peak RSS max {max(r['peak_rss_mib'] for r in group):.0f} MiB; {projection(cpu)}")
    print(json.dumps({k: {kk: v[kk] for kk in ("frames", "events", "bytes", "timings", "wall_s", "cpu_s",
                                                "peak_rss_mib")} for k, v in runs.items()}))


if __name__ == "__main__":
    main()
