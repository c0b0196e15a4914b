"""Where the simulator's time goes on a real paper scene: its cost with each part of the pixel model turned off.

Renders a clip of a ``paper``-preset scene (dvxplorer, one full 360-degree yaw sweep at 20 deg/s, the
scene's own world and drawn simulator parameters, the frame times the generator plans), then feeds it to
the simulator (one thread, chunks of 32 frames as ``generate`` does) with the scene's config and with one
part of the model off at a time: the photoreceptor filter (``cutoff_hz = 0``), the leak (and its per-event
jitter alone), the shot noise, the refractory period; ``bare`` has all four off, ``silent`` also thresholds
no pixel can cross (what a frame costs without any event: the per-pixel floor). The ablations alternate
in every repetition (this machine's speed drifts 10-20 % over minutes); the best of the repetitions is
printed with the median, the ratio to the scene's config measured in the same run, and the events per
frame (an ablation changes them: the refractory period and the filter change what fires).

    .venv/bin/python tests/perf/perf_simulator_ablation.py [--source procedural|synthetic] [--scene 0]
        [--start 1000] [--frames 400] [--repeat 3] [--json out.json]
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

CHUNK = 32
ABLATIONS: dict[str, dict[str, float]] = {
    "scene": {},
    "no filter": {"cutoff_hz": 0.0},
    "no leak": {"leak_rate_hz": 0.0},
    "no leak jitter": {"leak_jitter": 0.0},
    "no shot noise": {"shot_noise_rate_hz": 0.0},
    "no refractory": {"refractory_us": 0.0},
    "bare": {"cutoff_hz": 0.0, "leak_rate_hz": 0.0, "shot_noise_rate_hz": 0.0, "refractory_us": 0.0},
    "silent": {"cutoff_hz": 0.0, "leak_rate_hz": 0.0, "shot_noise_rate_hz": 0.0, "refractory_us": 0.0,
               "pos_threshold": 50.0, "neg_threshold": 50.0, "threshold_sigma": 0.0},
}


def scene_clip(source: str, index: int, start: int, n: int) -> tuple[np.ndarray, np.ndarray, object]:
    """Frames ``start .. start + n`` of scene ``index`` as ``generate`` renders them, their times, its config."""
    from panoscan.pipeline import generate as G
    from panoscan.pipeline import generate_scene as S
    from renderers.sampling import plan_render_times

    cfg = G.preset_config("paper", n=1, n_test=0, scan="yaw-sweep", source=source,
                          scan_overrides={"speed_dps": [20, 20], "yaw_extent_deg": [360, 360]})
    seeds = G.scene_seeds(cfg.seed, index)
    src, renderer, camera = S._source(cfg), S._renderer(cfg), G.resolve_sensor(cfg.sensor)
    traj = G.draw_scan(cfg, seeds["scan"])
    _, _, scaled = S._scene_panorama(cfg, src, camera, traj, index, seeds["source"])
    times = plan_render_times(traj, camera, max_px=cfg.max_px, min_rate_hz=cfg.min_rate_hz)
    t = times[start:start + n]
    if len(t) < 2 * CHUNK:
        raise SystemExit(f"scene {index} has {len(times)} frames: --start {start} leaves {len(t)}")
    return renderer.render(scaled, camera, traj.rotations(t)), t, G.simulator_config(cfg, seeds["sim_params"])


def run(frames: np.ndarray, t: np.ndarray, cfg: object) -> tuple[float, int]:
    """CPU seconds per frame of feeding the clip after a first chunk (untimed), and the events per frame."""
    from simulator import EventSimulator

    sim = EventSimulator(frames.shape[2], frames.shape[1], cfg, seed=7, num_threads=1)
    sim.feed(frames[:CHUNK], t[:CHUNK])
    n_ev, cpu = 0, 0.0
    for s in range(CHUNK, len(frames), CHUNK):
        c0 = time.process_time()
        n_ev += len(sim.feed(frames[s:s + CHUNK], t[s:s + CHUNK]))
        cpu += time.process_time() - c0
    nf = len(frames) - CHUNK
    return cpu / nf, n_ev // nf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", default="procedural")
    ap.add_argument("--scene", type=int, default=0)
    ap.add_argument("--start", type=int, default=1000, help="first frame of the clip in the scene's plan")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args()
    from panoscan.pipeline.execution import limit_threads

    limit_threads(1)
    frames, t, cfg = scene_clip(args.source, args.scene, args.start, args.frames)
    print(f"scene {args.scene} ({args.source}), frames {args.start}..{args.start + len(t)}, "
          f"{frames.shape[2]} x {frames.shape[1]}; its config: {cfg}")
    runs: dict[str, list[float]] = {k: [] for k in ABLATIONS}
    events: dict[str, int] = {}
    for _ in range(max(1, args.repeat)):
        for name, over in ABLATIONS.items():
            sec, events[name] = run(frames, t, dataclasses.replace(cfg, **over))
            runs[name].append(sec * 1e3)
    base = min(runs["scene"])
    rows = {k: {"ms_per_frame": min(v), "median": float(np.median(v)), "ratio": min(v) / base,
                "events_per_frame": events[k]} for k, v in runs.items()}
    print(f"{'':16s} {'ms/frame':>9s} {'median':>8s} {'ratio':>6s} {'events/frame':>13s}")
    for k, r in rows.items():
        print(f"{k:16s} {r['ms_per_frame']:9.2f} {r['median']:8.2f} {r['ratio']:6.2f} {r['events_per_frame']:13d}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "config": dataclasses.asdict(cfg), "results": rows}, f, indent=1)


if __name__ == "__main__":
    main()
