"""How much the planned frame spacing (``max_px``) changes the events, and what it costs (a script, not a test).

The generator renders a frame whenever some sensor pixel may have moved ``max_px`` pixels (0.5 by
default); between frames the simulator interpolates log intensity linearly. Fewer frames are cheaper but
the interpolation is coarser. This script renders one short scan of one panorama at several ``max_px``
and compares each event stream with the finest one (the reference), for the ``clean`` preset and for one
generator draw (threshold diversity: filter, noise, refractory):

- events: total count relative to the reference;
- count error: sum over pixels of |n - n_ref| / sum of n_ref (per-pixel event counts);
- timing: over the pixels whose count equals the reference's, the k-th event of a pixel against the k-th
  of the reference (median and 95th percentile of |dt| in microseconds), and the fraction of such pixels;
- cost: frames, render and simulate seconds (one thread for the simulator, numba's threads for remap).

    .venv/bin/python tests/perf/perf_sampling.py [--source procedural] [--sensor dvxplorer] [--yaw 30]
        [--speed 20] [--max-px 0.125 0.25 0.5 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)


def run_stream(pano: np.ndarray, camera, traj, times: np.ndarray, cfg, chunk: int = 32) -> tuple[np.ndarray, dict]:
    """Render the frames at ``times`` and simulate them in chunks; the events and the seconds per stage."""
    from renderers import create
    from simulator import EventSimulator

    renderer = create("remap")
    sim = EventSimulator(camera.width, camera.height, cfg, seed=7, num_threads=1)
    out = []
    cost = {"render": 0.0, "simulate": 0.0}
    for s in range(0, len(times), chunk):
        t = times[s:s + chunk]
        t0 = time.perf_counter()
        frames = renderer.render(pano, camera, traj.rotations(t))
        t1 = time.perf_counter()
        out.append(sim.feed(frames, t))
        cost["render"] += t1 - t0
        cost["simulate"] += time.perf_counter() - t1
    from panoscan.events import concat_events

    return concat_events(out), cost


def compare(ev: np.ndarray, ref: np.ndarray, npix: int, width: int, t_end: int) -> dict:
    """The event statistics of ``ev`` against ``ref`` (both up to ``t_end``; see the module notes)."""
    ev = ev[ev["t"] <= t_end]
    ref = ref[ref["t"] <= t_end]

    def by_pixel(e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pix = e["y"].astype(np.int64) * width + e["x"]
        order = np.lexsort((e["t"], pix))
        return pix[order], e["t"][order], np.bincount(pix, minlength=npix)

    pa, ta, na = by_pixel(ev)
    pb, tb, nb = by_pixel(ref)
    same = na == nb
    sel_a = same[pa]
    sel_b = same[pb]
    dt = np.abs(ta[sel_a] - tb[sel_b]) if sel_a.any() else np.zeros(1)
    active = nb > 0
    return {"events": int(len(ev)), "events_vs_ref": len(ev) / max(1, len(ref)),
            "count_error": float(np.abs(na - nb).sum() / max(1, nb.sum())),
            "pixels_same_count": float(same[active].mean()) if active.any() else 1.0,
            "dt_median_us": float(np.median(dt)), "dt_p95_us": float(np.percentile(dt, 95))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="procedural")
    ap.add_argument("--height", type=int, default=2048, help="panorama rows (procedural)")
    ap.add_argument("--sensor", default="dvxplorer")
    ap.add_argument("--yaw", type=float, default=30.0, help="degrees of yaw swept")
    ap.add_argument("--speed", type=float, default=20.0, help="deg/s")
    ap.add_argument("--max-px", type=float, nargs="+", default=[0.125, 0.25, 0.5, 1.0, 2.0])
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()

    from panoscan.pipeline.generate import resolve_sensor
    from panoscan.trajectories import sample_scan
    from renderers.sampling import plan_render_times
    from renderers.sources import open_source
    from simulator import SimulatorConfig

    camera = resolve_sensor(args.sensor)
    src_cfg = {"height": args.height} if args.source == "procedural" else {}
    t0 = time.perf_counter()
    pano = open_source(args.source, **src_cfg).panorama(0, 1)
    lum = np.asarray(pano.luminance, np.float32) / np.float32(pano.y_white)
    print(f"panorama {args.source} {lum.shape[0]}x{lum.shape[1]} in {time.perf_counter() - t0:.1f} s; "
          f"sensor {args.sensor} {camera.width}x{camera.height}; {args.yaw:.0f} deg of yaw at {args.speed:.0f} deg/s")
    traj = sample_scan("yaw-sweep", np.random.default_rng(3), speed_dps=(args.speed, args.speed),
                       yaw_extent_deg=(args.yaw, args.yaw))
    configs = {"clean": SimulatorConfig.preset("clean"),
               "randomized": SimulatorConfig.randomized(np.random.default_rng(11))}
    c = configs["randomized"]
    print(f"randomized draw: C+ {c.pos_threshold:.3f}, C- {c.neg_threshold:.3f}, sigma {c.threshold_sigma:.3f}, "
          f"cutoff {c.cutoff_hz:.0f} Hz, refractory {c.refractory_us:.0f} us, shot {c.shot_noise_rate_hz:.2f} Hz")
    steps = sorted(args.max_px)
    plans = {mp: plan_render_times(traj, camera, max_px=mp) for mp in steps}
    t_end = int(min(p[-1] for p in plans.values()))
    rows = []
    for name, cfg in configs.items():
        ref = None
        for mp in steps:
            ev, cost = run_stream(lum, camera, traj, plans[mp], cfg)
            if ref is None:
                ref = ev
            row = {"config": name, "max_px": mp, "frames": len(plans[mp]),
                   "render_s": round(cost["render"], 2), "simulate_s": round(cost["simulate"], 2),
                   **compare(ev, ref, camera.width * camera.height, camera.width, t_end)}
            rows.append(row)
            print(f"  {name:10s} max_px {mp:5.3f}: {row['frames']:5d} frames, render {row['render_s']:6.2f} s, "
                  f"simulate {row['simulate_s']:6.2f} s, {row['events']:9,d} events ({row['events_vs_ref']:.4f} x ref), "
                  f"count error {100 * row['count_error']:5.2f} %, same-count pixels {100 * row['pixels_same_count']:5.1f} %, "
                  f"|dt| median {row['dt_median_us']:6.1f} us, p95 {row['dt_p95_us']:7.1f} us")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
