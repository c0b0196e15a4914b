"""Scene-file event throughput and size: write / read M events/s and bytes per event on disk.

A realistic stream: a 640 x 480 sensor panning across a textured panorama (rectangles of different
brightness plus smooth shading, slight vertical wobble), events from a per-pixel log-intensity threshold
model with crossing times interpolated between frames and 0.1 Hz/pixel background noise. At the default
contrast this gives about 2.4 M events/s of scan time: spatially coherent x, y along the moving edges,
correlated polarities, sorted t with mostly 0-2 us increments. ``--source simulator`` uses
``simulator.EventSimulator`` on the same frames instead (when that package is importable).

Each compression preset of :class:`panoscan.format.SceneWriter` is measured in the same run as the plain
uncompressed baseline (``none``): write = events in memory -> complete, renamed file (checks, buffering,
ms_to_idx, close); read = ``Scene.iter_events`` over the whole file; window = 1000 random 10 ms
``Scene.events(t0, t1)`` reads.

    .venv/bin/python tests/perf/perf_format.py [--events 20000000] [--repeat 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from panoscan.events import EVENT_DTYPE  # noqa: E402
from panoscan.format import COMPRESSION_PRESETS, Scene, SceneWriter  # noqa: E402
from panoscan.provenance import provenance  # noqa: E402


def _texture(width: int, height: int, contrast: float, rng: np.random.Generator) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    pw, ph = 6000, height + 16
    L = np.zeros((ph, pw), np.float32)
    for _ in range(900):
        w, h = int(rng.integers(8, 200)), int(rng.integers(8, 200))
        x0, y0 = int(rng.integers(0, pw - w)), int(rng.integers(0, ph - h))
        L[y0:y0 + h, x0:x0 + w] += rng.normal(0, 0.6) * contrast
    L += gaussian_filter(rng.normal(0, 1.0, L.shape).astype(np.float32), 6) * contrast
    return gaussian_filter(L, 1.2)


def _frames(L: np.ndarray, width: int, height: int, speed_px_s: float, step_px: float) -> Iterator[tuple]:
    """Yield (t_us float, log-frame) of a camera panning along the texture."""
    dt = step_px / speed_px_s
    k = 0
    pw = L.shape[1]
    while True:
        s = k * step_px
        i, f = int(s), s - int(s)
        i %= pw - width - 2
        yoff = 8 + 3 * np.sin(2 * np.pi * 0.3 * k * dt)
        j, g = int(yoff), yoff - int(yoff)
        row = (1 - g) * L[j:j + height, i:i + width + 1] + g * L[j + 1:j + 1 + height, i:i + width + 1]
        yield k * dt * 1e6, (1 - f) * row[:, :-1] + f * row[:, 1:]
        k += 1


def panning_stream(n_events: int, width: int = 640, height: int = 480, *, speed_px_s: float = 180.0,
                   step_px: float = 0.5, threshold: float = 0.2, noise_hz: float = 0.1, contrast: float = 0.4,
                   seed: int = 0, chunk: int = 1_000_000) -> Iterator[np.ndarray]:
    """Events of a panning scene, about ``chunk`` at a time, until ``n_events`` (threshold model)."""
    rng = np.random.default_rng(seed)
    L = _texture(width, height, contrast, rng)
    C = threshold
    ref = prev = None
    t_prev = 0.0
    buf: list[np.ndarray] = []
    nbuf = total = 0
    for t1, cur in _frames(L, width, height, speed_px_s, step_px):
        if total >= n_events:
            break
        if ref is None:
            ref = cur + rng.uniform(-C, C, cur.shape).astype(np.float32) * 0.5
            prev, t_prev = cur, t1
            continue
        d = cur - ref
        n = np.floor(np.abs(d) / C).astype(np.int64)
        idx = np.flatnonzero(n)
        cnt = n.ravel()[idx]
        pol = np.sign(d.ravel()[idx]).astype(np.int8)
        rep = np.repeat(idx, cnt)
        jj = np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt) + 1
        pr = np.repeat(pol, cnt)
        lev = ref.ravel()[rep] + pr * jj * C
        lp, lc = prev.ravel()[rep], cur.ravel()[rep]
        den = lc - lp
        frac = np.clip(np.where(np.abs(den) > 1e-9, (lev - lp) / np.where(den == 0, 1, den), 1.0), 0, 1)
        tt = (t_prev + frac * (t1 - t_prev)).astype(np.int64)
        ref.ravel()[idx] += pol * cnt * C
        nn = int(rng.poisson(noise_hz * width * height * (t1 - t_prev) * 1e-6))
        if nn:
            rep = np.concatenate([rep, rng.integers(0, width * height, nn)])
            tt = np.concatenate([tt, rng.integers(int(t_prev), int(t1), nn)])
            pr = np.concatenate([pr, rng.choice(np.array([-1, 1], np.int8), nn)])
        o = np.argsort(tt, kind="stable")
        ev = np.empty(o.size, dtype=EVENT_DTYPE)
        ev["x"], ev["y"], ev["t"], ev["p"] = rep[o] % width, rep[o] // width, tt[o], pr[o]
        buf.append(ev)
        nbuf += ev.size
        total += ev.size
        if nbuf >= chunk:
            yield np.concatenate(buf)
            buf, nbuf = [], 0
        prev, t_prev = cur, t1
    if buf:
        yield np.concatenate(buf)


def simulator_stream(n_events: int, width: int = 640, height: int = 480, **kw) -> Iterator[np.ndarray]:
    """The same panning frames through ``simulator.EventSimulator`` (linear luminance in)."""
    from simulator import EventSimulator, SimulatorConfig

    rng = np.random.default_rng(kw.get("seed", 0))
    L = _texture(width, height, kw.get("contrast", 0.4), rng)
    sim = EventSimulator(width, height, SimulatorConfig(), seed=0)
    total = 0
    buf: list[np.ndarray] = []
    for t, lf in _frames(L, width, height, kw.get("speed_px_s", 180.0), kw.get("step_px", 0.5)):
        if total >= n_events:
            break
        ev = sim.feed((np.exp(lf) * 100.0).astype(np.float32), int(t))
        if len(ev):
            buf.append(ev)
            total += len(ev)
        if sum(len(b) for b in buf) >= 1_000_000:
            yield np.concatenate(buf)
            buf = []
    if buf:
        yield np.concatenate(buf)


def measure(chunks: list[np.ndarray], preset: str, folder: Path, repeat: int) -> dict:
    n = sum(len(c) for c in chunks)
    path = folder / f"perf-{preset}.h5"
    best_w = best_r = best_win = best_wc = best_rc = float("inf")
    for _ in range(repeat):
        if path.exists():
            path.unlink()
        t0, c0 = time.perf_counter(), time.process_time()
        with SceneWriter(path, width=640, height=480, compression=preset) as w:
            for c in chunks:
                w.write_events(c)
        best_w = min(best_w, time.perf_counter() - t0)
        best_wc = min(best_wc, time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        m = 0
        with Scene(path) as s:
            for ev in s.iter_events(1_000_000):
                m += len(ev)
        best_r = min(best_r, time.perf_counter() - t0)
        best_rc = min(best_rc, time.process_time() - c0)
        if m != n:
            raise RuntimeError(f"read {m} events, wrote {n}")
        with Scene(path) as s:
            t_first, t_last = s.t_range_us
            starts = np.random.default_rng(1).integers(t_first, max(t_first + 1, t_last - 10_000), 1000)
            t0 = time.perf_counter()
            for a in starts:
                s.events(int(a), int(a) + 10_000)
            best_win = min(best_win, time.perf_counter() - t0)
    import h5py

    with h5py.File(path, "r") as f:
        per_field = {k: f["events"][k].id.get_storage_size() / n for k in ("x", "y", "t", "p")}
        ms_bytes = f["events/ms_to_idx"].id.get_storage_size()
    size = path.stat().st_size
    path.unlink()
    return {"preset": preset, "events": n, "write_meps": n / best_w / 1e6, "read_meps": n / best_r / 1e6,
            "write_cpu_meps": n / best_wc / 1e6, "read_cpu_meps": n / best_rc / 1e6,
            "window_reads_per_s": 1000 / best_win, "bytes_per_event": size / n,
            "field_bytes_per_event": per_field, "ms_to_idx_bytes": ms_bytes, "file_bytes": size}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--events", type=int, default=20_000_000)
    ap.add_argument("--repeat", type=int, default=2, help="best of N runs")
    ap.add_argument("--presets", default=",".join(COMPRESSION_PRESETS))
    ap.add_argument("--source", choices=("synthetic", "simulator"), default="synthetic")
    ap.add_argument("--contrast", type=float, default=0.4, help="texture contrast (event rate)")
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    provenance()  # git hash etc. are looked up once per process: not part of the write timing
    t0 = time.perf_counter()
    gen = simulator_stream if args.source == "simulator" else panning_stream
    chunks = list(gen(args.events, contrast=args.contrast))
    n = sum(len(c) for c in chunks)
    t = np.concatenate([c["t"][[0, -1]] for c in chunks])
    dur = (t[-1] - t[0]) * 1e-6
    print(f"stream: {n / 1e6:.2f} M events over {dur:.2f} s of scan ({n / dur / 1e6:.2f} M events/s), "
          f"{args.source}, made in {time.perf_counter() - t0:.1f} s; raw {EVENT_DTYPE.itemsize * n / 1e6:.0f} MB "
          f"({EVENT_DTYPE.itemsize} B/event in memory)")
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    if "none" not in presets:
        presets.append("none")
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        rows = [measure(chunks, p, Path(tmp), args.repeat) for p in presets]
    base = next(r for r in rows if r["preset"] == "none")
    head = (f"{'preset':8s} {'write Mev/s':>12s} {'(cpu)':>6s} {'x base':>7s} {'read Mev/s':>11s} {'(cpu)':>6s} "
            f"{'x base':>7s} {'10ms win/s':>11s} {'B/event':>8s} {'x base':>7s}   x / y / t / p  B/event")
    print(head)
    print("-" * len(head))
    for r in rows:
        fb = r["field_bytes_per_event"]
        print(f"{r['preset']:8s} {r['write_meps']:12.2f} {r['write_cpu_meps']:6.1f} "
              f"{r['write_meps'] / base['write_meps']:7.2f} {r['read_meps']:11.2f} {r['read_cpu_meps']:6.1f} "
              f"{r['read_meps'] / base['read_meps']:7.2f} {r['window_reads_per_s']:11.0f} "
              f"{r['bytes_per_event']:8.3f} {r['bytes_per_event'] / base['bytes_per_event']:7.3f}   "
              f"{fb['x']:.3f} / {fb['y']:.3f} / {fb['t']:.3f} / {fb['p']:.3f}")
    print(f"goal: <= 4 B/event at >= 5 M events/s write. Mev/s = wall clock, (cpu) = per CPU-second of this "
          f"process; {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}.")
    if args.json:
        Path(args.json).write_text(json.dumps({"events": n, "stream_rate_meps": n / dur / 1e6, "rows": rows},
                                              indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
