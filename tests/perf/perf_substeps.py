"""How many filter sub-steps the simulator needs, and what they cost (a script, not a test).

Between two frames the photoreceptor filter follows ``tau(I)``, which changes with the intensity inside
the interval; the simulator splits a long interval into sub-steps (``filter_substep_fraction``), up to
``max_filter_substeps``. This script renders one short scan of one panorama once (dvxplorer, frames at the
generator's ``max_px``), simulates it with a generator draw at several photoreceptor cutoffs and sub-step
caps and quiet-pixel tolerances (``filter_quiet_tolerance``), and compares each event stream with a fine
reference (64 sub-steps, steps below tau / 12, no one-step pixels), with the
statistics of ``perf_sampling.py`` (count error, event-time error over pixels with the reference's count).
The simulator runs on one thread; its seconds are the cost.

    .venv/bin/python tests/perf/perf_substeps.py [--yaw 15] [--cutoffs 900 465 100] [--caps 8 4 2]
        [--quiet-tols 0 1e-3] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="procedural")
    ap.add_argument("--height", type=int, default=2048, help="panorama rows (procedural)")
    ap.add_argument("--sensor", default="dvxplorer")
    ap.add_argument("--yaw", type=float, default=15.0, help="degrees of yaw swept")
    ap.add_argument("--speed", type=float, default=20.0, help="deg/s")
    ap.add_argument("--cutoffs", type=float, nargs="+", default=[900.0, 465.0, 100.0], help="Hz")
    ap.add_argument("--caps", type=int, nargs="+", default=[8, 4, 2], help="max_filter_substeps to compare")
    ap.add_argument("--quiet-tols", type=float, nargs="+", default=[0.0, 1e-3],
                    help="filter_quiet_tolerance values to compare (log units; 0: every pixel takes its sub-steps)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()

    from perf_sampling import compare

    from panoscan.events import concat_events
    from panoscan.pipeline.generate import resolve_sensor
    from panoscan.trajectories import sample_scan
    from renderers import create
    from renderers.sampling import plan_render_times
    from renderers.sources import open_source
    from simulator import EventSimulator, SimulatorConfig

    camera = resolve_sensor(args.sensor)
    src_cfg = {"height": args.height} if args.source == "procedural" else {}
    pano = open_source(args.source, **src_cfg).panorama(0, 1)
    lum = np.asarray(pano.luminance, np.float32) / np.float32(pano.y_white)
    traj = sample_scan("yaw-sweep", np.random.default_rng(3), speed_dps=(args.speed, args.speed),
                       yaw_extent_deg=(args.yaw, args.yaw))
    times = plan_render_times(traj, camera, max_px=0.5)
    frames = create("remap").render(lum, camera, traj.rotations(times))
    base = SimulatorConfig.randomized(np.random.default_rng(11))
    print(f"panorama {args.source} {lum.shape[0]}x{lum.shape[1]}, sensor {args.sensor}, {len(times)} frames "
          f"(mean interval {np.diff(times).mean():.0f} us); draw: C+ {base.pos_threshold:.3f}, "
          f"refractory {base.refractory_us:.0f} us, shot {base.shot_noise_rate_hz:.2f} Hz")

    def run(cfg: SimulatorConfig) -> tuple[np.ndarray, float]:
        sim = EventSimulator(camera.width, camera.height, cfg, seed=7, num_threads=1)
        out = []
        t0 = time.perf_counter()
        for s in range(0, len(times), 32):
            out.append(sim.feed(frames[s:s + 32], times[s:s + 32]))
        return concat_events(out), time.perf_counter() - t0

    rows = []
    variants = [(64, 1.0 / 12.0, 0.0)] + [(c, 1.0 / 3.0, q) for c in args.caps for q in args.quiet_tols]
    for cutoff in args.cutoffs:
        ref = None
        for cap, frac, quiet in variants:
            cfg = dataclasses.replace(base, cutoff_hz=cutoff, max_filter_substeps=cap, filter_substep_fraction=frac,
                                      filter_quiet_tolerance=quiet)
            ev, sec = run(cfg)
            if ref is None:
                ref = ev
            row = {"cutoff_hz": cutoff, "max_filter_substeps": cap, "filter_substep_fraction": frac,
                   "filter_quiet_tolerance": quiet,
                   "simulate_s": round(sec, 2), **compare(ev, ref, camera.width * camera.height, camera.width,
                                                          int(times[-1]))}
            rows.append(row)
            print(f"  cutoff {cutoff:5.0f} Hz, {cap:2d} sub-steps (tau/{1 / frac:.0f}), quiet tolerance {quiet:g}: "
                  f"simulate {sec:6.2f} s, "
                  f"{row['events']:9,d} events ({row['events_vs_ref']:.4f} x ref), count error "
                  f"{100 * row['count_error']:5.2f} %, same-count pixels {100 * row['pixels_same_count']:5.1f} %, "
                  f"|dt| median {row['dt_median_us']:5.1f} us, p95 {row['dt_p95_us']:6.1f} us", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
