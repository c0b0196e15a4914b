"""Reference-free metrics cost on a 512 x 1024 panorama: EventContext build and per-method metric time.

Setup: the ``dvxplorer`` camera preset (640 x 480, radtan) on a ``yaw-sweep`` scan (a full turn at
10 deg/s, about 36 s + ramps, from ``panoscan.trajectories``). Events are uniform in time and sensor
position (their cost does not depend on their content); ``--events`` sets how many (27 M is the size of the
prototype's 12.6 s scan). The metric time is measured on a smooth random panorama (the values do not
matter here). Runs single-threaded (numba threads = 1).

    .venv/bin/python tests/perf/perf_reference_free.py [--events 30000000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main(argv: list[str] | None = None) -> int:
    """Run the measurement and print (or write) the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=30_000_000)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--speed", type=float, default=10.0, help="yaw speed, deg/s")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import numba

    numba.set_num_threads(1)
    from benchmark.metrics import reference_free as rf
    from panoscan.events import make_events
    from panoscan.geometry import Camera
    from panoscan.provenance import provenance
    from panoscan.trajectories import sample_scan

    H, W = args.height, 2 * args.height
    cam = Camera.preset("dvxplorer")
    traj = sample_scan("yaw-sweep", np.random.default_rng(0), speed_dps=(args.speed, args.speed))
    rng = np.random.default_rng(1)
    n = args.events
    t = np.sort(rng.integers(traj.t_us[0], traj.t_us[-1], n))
    ev = make_events(rng.integers(0, cam.width, n), rng.integers(0, cam.height, n), t,
                     rng.choice(np.array([-1, 1]), n))
    # compile the kernels outside the timings
    rf.EventContext.from_arrays(ev[:10_000], cam, traj.t_us, traj.q, 64, 128)

    t0 = time.perf_counter()
    ctx = rf.EventContext.from_arrays(ev, cam, traj.t_us, traj.q, H, W)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    M, S, steps = rf.motion_tensor(cam, traj.t_us, traj.q, H, W, (int(traj.t_us[0]), int(traj.t_us[-1])))
    motion = time.perf_counter() - t0
    pred = rf.gaussian_blur(rng.random((H, W)), 2.0)
    timings: dict[str, float] = {}
    for name, fn in (("e_align", lambda: rf.e_align(pred, ctx)),
                     ("js_divergence", lambda: rf.js_divergence(pred, ctx)),
                     ("e_pe", lambda: rf.e_pe(pred, ctx)),
                     ("evaluate (all three)", lambda: rf.evaluate(pred, ctx)),
                     ("e_align register=yaw", lambda: rf.e_align(pred, ctx, register="yaw"))):
        fn()
        t0 = time.perf_counter()
        fn()
        timings[name] = time.perf_counter() - t0
    out = {
        "panorama": [H, W], "camera": "dvxplorer", "scan_s": traj.duration_us * 1e-6, "events": n,
        "context_build_s": build, "event_map_s": ctx.info["time_event_map_s"],
        "motion_tensor_s": motion, "motion_steps": steps, "pairs": ctx.info.get("pairs"),
        "metric_s": timings, "provenance": provenance(),
    }
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))
    print(f"{H}x{W}, dvxplorer, {out['scan_s']:.1f} s yaw sweep, {n / 1e6:.1f} M events")
    print(f"  context build {build:.2f} s (event map {out['event_map_s']:.2f} s, motion tensor {motion:.2f} s, "
          f"{steps} steps)")
    for k, v in timings.items():
        print(f"  {k}: {v * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
