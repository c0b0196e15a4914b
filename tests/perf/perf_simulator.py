"""Benchmark of the event simulator (a script, not a test): frames/s and events/s on a panning scene.

The scene is a 1/f-like random texture (log contrast scaled to a mean log gradient of 0.04 per pixel)
panning by 0.5 px per frame at 1 kHz (bilinear shift), rendered before timing; a run of N frames goes
back and forth over the pre-rendered frames (a velocity reversal at each end). Frames are fed in chunks
of 50 as the generation pipeline does; only the simulator calls are timed (``feed``, and v2e's
``generate_events``), not the copying of the input frames out of the pre-rendered stack. For each size (346x260, 640x480) and thread count (1 and 2, or
``--threads``) it runs the ``noisy`` and ``clean`` presets and ``--randomized`` draws of
``SimulatorConfig.randomized`` (the generator's per-scene parameters, threshold diversity), printing
frames/s (the best of ``--repeat`` runs, and their median: this machine is shared, so single
runs vary by 10-20 %), events/s and, for one thread, the CPU-time rate (frames per CPU second: what a single-threaded
worker achieves when the machine is not shared). Memory: the peak of numpy allocations during a short
run (tracemalloc), beyond the pre-rendered frames.

When ``V2E_ROOT`` points at a v2e checkout, v2e's ``EventEmulator`` runs on the same frames (x 255, v2e's
DN units; cpu; torch threads = numba threads) with the matching preset, and the script prints the speed
ratio and compares the event counts of ``clean``. v2e's GUI/IO-only imports (screeninfo, easygui,
engineering_notation, dv_processing) are stubbed when missing.

Usage: ``.venv/bin/python tests/perf/perf_simulator.py [--frames N346 N640] [--threads T ...] [--randomized K]``
(defaults: 4000 frames at 346x260, 1500 at 640x480, threads 1 and 2, 3 randomized draws).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
import tracemalloc
import types

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from simulator import EventSimulator, SimulatorConfig  # noqa: E402

CHUNK = 50


def panning_frames(w: int, h: int, n: int, seed: int = 0) -> np.ndarray:
    """``n`` frames of a texture panning 0.5 px per frame (float32 linear luminance, mean ~0.3)."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    tw = w + n // 2 + 4
    tex = sum(gaussian_filter(rng.standard_normal((h, tw)), s, mode="wrap") * s for s in (2, 8, 32))
    tex *= 0.04 / np.abs(np.diff(tex, axis=1)).mean()
    img = (np.exp(tex - tex.mean()) * 0.3).astype(np.float32)
    half = 0.5 * (img[:, :-1] + img[:, 1:])
    out = np.empty((n, h, w), np.float32)
    for k in range(n):
        out[k] = (img if k % 2 == 0 else half)[:, k // 2:k // 2 + w]
    return out


def sequence(frames: np.ndarray, n: int) -> np.ndarray:
    """Frame indices 0..M-1, M-2..1, 0.. (back and forth) of length n."""
    m = len(frames)
    cycle = np.concatenate([np.arange(m), np.arange(m - 2, 0, -1)])
    return np.resize(cycle, n)


def run_ours(frames: np.ndarray, idx: np.ndarray, cfg: SimulatorConfig, threads: int | None,
             memory: bool = True, repeat: int = 1) -> dict:
    """Feed the frames ``idx`` in chunks; the best of ``repeat`` runs (fresh simulators) and their median."""
    h, w = frames.shape[1:]
    t = np.arange(len(idx), dtype=np.int64) * 1000
    runs = []
    for _ in range(max(1, repeat)):
        sim = EventSimulator(w, h, cfg, seed=1, num_threads=threads)
        sim.feed(frames[idx[:CHUNK]], t[:CHUNK])  # warm-up (kernels loaded/compiled, buffers sized)
        n_ev = 0
        dt = cpu = 0.0
        for i in range(CHUNK, len(idx), CHUNK):
            chunk = frames[idx[i:i + CHUNK]]  # input preparation, not timed (as for v2e)
            t0 = time.perf_counter()
            c0 = time.process_time()
            n_ev += len(sim.feed(chunk, t[i:i + CHUNK]))
            dt += time.perf_counter() - t0
            cpu += time.process_time() - c0
        runs.append((dt, cpu))
    dt, cpu = min(runs)
    nf = len(idx) - CHUNK
    out = {"fps": nf / dt, "cpu_fps": nf / cpu, "ev_per_s": n_ev / dt, "events": n_ev, "frames": nf,
           "fps_median": nf / float(np.median([r[0] for r in runs])), "repeat": len(runs)}
    if memory:  # a separate short run: tracemalloc slows everything down
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        sim = EventSimulator(w, h, cfg, seed=1, num_threads=threads)
        for i in range(0, min(len(idx), 10 * CHUNK), CHUNK):
            sim.feed(frames[idx[i:i + CHUNK]], t[i:i + CHUNK])
        out["peak_mb"] = (tracemalloc.get_traced_memory()[1] - base) / 2**20
        tracemalloc.stop()
    return out


def _stub_v2e_imports() -> None:
    stubs = {
        "screeninfo": {"get_monitors": lambda: []},
        "engineering_notation": {"EngNumber": lambda x, *a, **k: str(x)},
        "easygui": {},
        "dv_processing": {},
    }
    for name, attrs in stubs.items():
        try:
            __import__(name)
        except ImportError:
            mod = types.ModuleType(name)
            for k, v in attrs.items():
                setattr(mod, k, v)
            sys.modules[name] = mod


def run_v2e(root: str, frames: np.ndarray, idx: np.ndarray, preset: str, threads: int | None,
            repeat: int = 1) -> dict:
    """v2e's EventEmulator on the same frames: the best of ``repeat`` runs (fresh emulators) and their median."""
    _stub_v2e_imports()
    sys.path.insert(0, root)
    import torch
    from v2ecore.emulator import EventEmulator

    if threads:
        torch.set_num_threads(threads)
    import logging

    logging.getLogger("v2ecore").setLevel(logging.ERROR)
    p = SimulatorConfig.preset(preset)
    runs = []
    for _ in range(max(1, repeat)):
        emu = EventEmulator(pos_thres=p.pos_threshold, neg_thres=p.neg_threshold, sigma_thres=p.threshold_sigma,
                            cutoff_hz=p.cutoff_hz, leak_rate_hz=p.leak_rate_hz,
                            refractory_period_s=p.refractory_us * 1e-6, shot_noise_rate_hz=p.shot_noise_rate_hz,
                            leak_jitter_fraction=p.leak_jitter, noise_rate_cov_decades=p.leak_rate_spread_decades,
                            seed=1, device="cpu")
        emu.generate_events(frames[idx[0]] * 255.0, 0.0)
        n_ev = 0
        dt = 0.0
        for k in range(1, len(idx)):
            frame = frames[idx[k]] * 255.0  # input preparation, not timed (as for ours)
            t0 = time.perf_counter()
            ev = emu.generate_events(frame, k * 1e-3)
            dt += time.perf_counter() - t0
            n_ev += 0 if ev is None else len(ev)
        runs.append(dt)
    dt = min(runs)
    return {"fps": (len(idx) - 1) / dt, "ev_per_s": n_ev / dt, "events": n_ev, "frames": len(idx) - 1,
            "fps_median": (len(idx) - 1) / float(np.median(runs)), "repeat": len(runs)}


def v2e_subprocess(root: str, n: int, preset: str, threads: int, repeat: int) -> dict:
    """v2e in its own process (its torch thread pool must not compete with numba's)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--v2e-worker", preset, "--v2e-frames", str(n),
           "--threads", str(threads), "--repeat", str(repeat)]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "V2E_ROOT": root})
    if res.returncode != 0:
        raise SystemExit(f"v2e run failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs=2, default=(4000, 1500), metavar=("N346", "N640"))
    ap.add_argument("--threads", type=int, nargs="+", default=None, help="thread counts (default: 1 2)")
    ap.add_argument("--randomized", type=int, default=3, metavar="K", help="randomized configs per size")
    ap.add_argument("--v2e-frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement: the best is reported, and the median")
    ap.add_argument("--v2e-worker", metavar="PRESET", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.v2e_worker:
        frames = panning_frames(346, 260, 400)
        print(json.dumps(run_v2e(os.environ["V2E_ROOT"], frames, sequence(frames, args.v2e_frames),
                                 args.v2e_worker, args.threads[0] if args.threads else None, args.repeat)))
        return
    import numba

    thread_counts = args.threads or [1, 2]
    thread_counts = [min(n, numba.config.NUMBA_NUM_THREADS) for n in thread_counts]
    print(f"simulator benchmark: panning texture 0.5 px/frame at 1 kHz, chunks of {CHUNK}, threads {thread_counts}, "
          f"{os.cpu_count()} CPUs (other processes may contend: wall-clock rates are then low, CPU-time rates less so)")
    rng = np.random.default_rng(2024)
    rand = [SimulatorConfig.randomized(rng) for _ in range(args.randomized)]
    configs = [("noisy", SimulatorConfig.preset("noisy")), ("clean", SimulatorConfig.preset("clean"))]
    configs += [(f"randomized#{k} (C {c.pos_threshold:.2f}, {c.cutoff_hz:.0f} Hz, refr {c.refractory_us:.0f} us)", c)
                for k, c in enumerate(rand)]
    targets = {(346, 260): 2000.0, (640, 480): 500.0}
    for (w, h), n in zip(targets, args.frames):
        frames = panning_frames(w, h, min(n, 400))
        idx = sequence(frames, n)
        print(f"  {w}x{h} ({n} frames; target for noisy with 2 threads >= {targets[(w, h)]:.0f} frames/s):")
        for name, cfg in configs:
            for th in thread_counts:
                short = idx[: n if name in ("noisy", "clean") else max(2 * CHUNK, n // 2)]
                r = run_ours(frames, short, cfg, th, memory=(th == thread_counts[0] and name == "noisy"),
                             repeat=args.repeat)
                cpu = f", {r['cpu_fps']:7.0f} frames/CPU-s" if th == 1 else ""
                mem = f", peak extra memory {r['peak_mb']:.1f} MiB" if "peak_mb" in r else ""
                print(f"    {name:44s} {th} thread(s): {r['fps']:7.0f} frames/s (median {r['fps_median']:5.0f}){cpu}, "
                      f"{r['ev_per_s'] / 1e6:6.2f} M events/s, "
                      f"{r['events'] / r['frames']:6.0f} events/frame{mem}")
    root = os.environ.get("V2E_ROOT")
    if not root:
        print("v2e comparison skipped (set V2E_ROOT to a v2e checkout)")
        return
    w, h = 346, 260
    frames = panning_frames(w, h, 400)
    idx = sequence(frames, args.v2e_frames)
    for preset in ("noisy", "clean"):
        for th in thread_counts:
            ours = run_ours(frames, idx, SimulatorConfig.preset(preset), th, memory=False, repeat=args.repeat)
            theirs = v2e_subprocess(root, args.v2e_frames, preset, th, args.repeat)
            print(f"  v2e {preset} {w}x{h}, {th} thread(s): {theirs['fps']:.0f} frames/s (median "
                  f"{theirs['fps_median']:.0f}), {theirs['ev_per_s'] / 1e6:.2f} M events/s; ours {ours['fps']:.0f} "
                  f"frames/s (median {ours['fps_median']:.0f}): ratio {ours['fps'] / theirs['fps']:.1f}x (of the "
                  f"medians {ours['fps_median'] / theirs['fps_median']:.1f}x)")
    # event counts of `clean` over the same frames (all of them, including the warm-up chunk)
    t = np.arange(len(idx), dtype=np.int64) * 1000
    clean = SimulatorConfig.preset("clean")
    counts = {}
    for name, cfg in (("ours (random initial reference)", clean),
                      ("ours (reference = first frame, like v2e)",
                       dataclasses.replace(clean, random_initial_reference=False))):
        sim = EventSimulator(w, h, cfg, seed=1, num_threads=thread_counts[-1])
        counts[name] = len(sim.feed(frames[idx], t))
    counts["v2e"] = theirs["events"]  # the clean run above, on the same frames
    ref = counts["v2e"]
    for name, c in counts.items():
        print(f"  clean events, {name}: {c:,} ({(c / ref - 1) * 100:+.1f} % vs v2e)")


if __name__ == "__main__":
    main()
