"""Streaming import of a large event file: time and peak memory (a script, not a test).

Writes a synthetic Prophesee EVT 2.0 file of ``--events`` events (default 100 M, ~400 MB; 640 x 480, sorted,
a TIME_HIGH word every 64 us), then, each in a fresh child process so peak RSS is its own:

- ``read``: the baseline: every byte of the file read in 8 MiB blocks and summed, no decoding;
- ``decode``: :func:`panoscan.pipeline.event_formats.open_event_file` + ``normalise_events`` (decode, check
  bounds and order, shift t), events counted and dropped;
- ``import``: ``panoscan.pipeline.capture.capture_scene`` into a fresh capture dataset (decode + SceneWriter,
  compressed HDF5), the real command's path.

Reports wall and process-CPU seconds, M events/s, peak RSS (ru_maxrss of the child) and the ratio of each
stage's wall time to the baseline's. On a shared machine compare CPU seconds; wall time includes waiting.

    .venv/bin/python tests/perf/perf_readers.py [--events 100000000] [--dir /tmp/perf_readers] [--keep]
        [--stages read decode import] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

HEADER = b"% evt 2.0\n% format EVT2;height=480;width=640\n% geometry 640x480\n% end\n"


def synthesize(path: str, n: int, rate_hz: float = 10e6, seed: int = 0, block: int = 1 << 22) -> None:
    """A sorted EVT 2.0 file of ``n`` events at ``rate_hz`` (TIME_HIGH words where t >> 6 changes)."""
    rng = np.random.default_rng(seed)
    t_prev_high = -1
    t0 = 0.0
    with open(path, "wb") as fh:
        fh.write(HEADER)
        done = 0
        while done < n:
            k = min(block, n - done)
            t = np.floor(t0 + np.cumsum(rng.exponential(1e6 / rate_hz, k))).astype(np.int64)
            t0 = float(t[-1])
            x = rng.integers(0, 640, k, dtype=np.uint32)
            y = rng.integers(0, 480, k, dtype=np.uint32)
            p = rng.integers(0, 2, k, dtype=np.uint32)
            high = t >> 6
            cd = (p << 28) | ((t & 0x3F).astype(np.uint32) << 22) | (x << 11) | y
            new = np.empty(k, dtype=bool)
            new[0] = high[0] != t_prev_high
            new[1:] = high[1:] != high[:-1]
            t_prev_high = int(high[-1])
            nh = int(new.sum())
            out = np.empty(k + nh, dtype="<u4")
            pos = np.arange(k) + np.cumsum(new)  # each CD word shifted by the TIME_HIGH words before it
            out[pos] = cd
            hpos = pos[new] - 1
            out[hpos] = (np.uint32(8) << 28) | (high[new].astype(np.uint32) & 0x0FFFFFFF)
            fh.write(out.tobytes())
            done += k


def child(stage: str, path: str, workdir: str) -> dict:
    """Run one stage in this process; returns its figures."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    n = 0
    if stage == "read":
        s = 0
        with open(path, "rb") as fh:  # the decoders read blocks the same way (no memory map)
            while True:
                block = np.fromfile(fh, dtype=np.uint8, count=1 << 23)
                if block.size == 0:
                    break
                s += int(block.sum(dtype=np.uint64))
        n = -1
    elif stage == "decode":
        from panoscan.pipeline.event_formats import StreamStats, normalise_events, open_event_file

        st = StreamStats()
        for ev in normalise_events(open_event_file(path), stats=st):
            n += len(ev)
    elif stage == "import":
        from panoscan.pipeline.capture import capture_scene

        out = os.path.join(workdir, "dataset")
        shutil.rmtree(out, ignore_errors=True)
        res = capture_scene(path, out, size=(640, 480), scene_id="synthetic")
        n = int(res.record["events"])
    wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu
    return {"stage": stage, "events": n, "wall_s": wall, "cpu_s": cpu,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def main() -> int:
    """Entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=100_000_000)
    ap.add_argument("--dir", default="/tmp/perf_readers")
    ap.add_argument("--stages", nargs="+", default=["read", "decode", "import"])
    ap.add_argument("--keep", action="store_true", help="keep the synthetic file and dataset")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", nargs=2, metavar=("STAGE", "PATH"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        if a.child[0] == "synth":
            synthesize(a.child[1], a.events)
            return 0
        print(json.dumps(child(a.child[0], a.child[1], a.dir)))
        return 0
    os.makedirs(a.dir, exist_ok=True)
    path = os.path.join(a.dir, f"synthetic_{a.events}.raw")
    if not os.path.exists(path):  # in a child: Linux carries ru_maxrss across fork + exec, so the stages'
        t = time.perf_counter()       # children must come from a small parent
        subprocess.run([sys.executable, __file__, "--events", str(a.events), "--child", "synth", path + ".tmp"],
                       check=True)
        os.replace(path + ".tmp", path)
        print(f"wrote {path}: {os.path.getsize(path) / 2**20:.0f} MiB in {time.perf_counter() - t:.1f} s", flush=True)
    rows = []
    for stage in a.stages:
        r = subprocess.run([sys.executable, __file__, "--dir", a.dir, "--child", stage, path], capture_output=True,
                           text=True, check=False)
        if r.returncode:
            print(r.stderr[-2000:], file=sys.stderr)
            return r.returncode
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = next((r for r in rows if r["stage"] == "read"), None)
    print(f"\n{'stage':8} {'events':>12} {'wall s':>8} {'cpu s':>8} {'Mev/s cpu':>10} {'peak MiB':>9} {'wall/read':>9}")
    for r in rows:
        rate = r["events"] / r["cpu_s"] / 1e6 if r["events"] > 0 and r["cpu_s"] > 0 else float("nan")
        ratio = r["wall_s"] / base["wall_s"] if base else float("nan")
        print(f"{r['stage']:8} {r['events']:>12,} {r['wall_s']:8.1f} {r['cpu_s']:8.1f} {rate:10.2f} "
              f"{r['peak_rss_mib']:9.0f} {ratio:9.2f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"events": a.events, "file_bytes": os.path.getsize(path), "rows": rows}, fh, indent=1)
    if not a.keep:
        os.remove(path)
        shutil.rmtree(os.path.join(a.dir, "dataset"), ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
