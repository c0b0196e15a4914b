"""ES-ICP speed on one core: frames per CPU-second, and how the cost grows with events per frame and map size.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python tests/perf/perf_es_icp.py [SCENE.h5] [--events N]

1. k-d trees: build and one frame's 1500 k=5 queries on a spherical map of n points: this package's numba
   tree (called from Python, as the ICP kernel calls it from inside) against scipy's cKDTree (the baseline,
   same run) and pykdtree when installed.
2. The front-end on ``--events`` events after the first ``--skip`` of a scene (the default skips a quick
   scene's start-up ramp, where the camera hardly turns and no keyframe is made) (default: a generated quick scene, or the
   tiny builder's scene when none is given): frames per CPU-second (process time, so other processes on a
   shared machine count less) and per wall-second, per-frame tracking cost, tree rebuild cost, for
   ``frame_events`` 500 / 1000 / 1500 / 3000 and for EROAM's re-association at every iteration.
3. ICP cost against the map size: one frame aligned against maps of growing size (synthetic arcs).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.es_icp import build_kdtree, icp_align, knn_batch, run


def _sphere_band(rng: np.random.Generator, n: int) -> np.ndarray:
    th = rng.uniform(-0.5, 0.5, n)
    ph = rng.uniform(-1.2, 1.2, n)
    return np.stack([np.cos(th) * np.sin(ph), np.sin(th), np.cos(th) * np.cos(ph)], 1)


def _best(f, reps: int = 5) -> float:
    best = np.inf
    for _ in range(reps):
        t0 = time.process_time()
        f()
        best = min(best, time.process_time() - t0)
    return best


def kdtree_table() -> None:
    from scipy.spatial import cKDTree

    try:
        from pykdtree.kdtree import KDTree as PyKD
    except ImportError:
        PyKD = None
    rng = np.random.default_rng(0)
    build_kdtree(_sphere_band(rng, 100))
    print("## k-d trees (CPU ms; 1500 queries, k = 5)")
    print("| map points | numba build | numba query | cKDTree build | cKDTree query | pykdtree build | pykdtree query |")
    print("|---|---|---|---|---|---|---|")
    for n in (5_000, 20_000, 50_000, 200_000):
        p = _sphere_band(rng, n)
        q = p[rng.integers(0, n, 1500)] + rng.normal(scale=1e-3, size=(1500, 3))
        tree = build_kdtree(p)
        knn_batch(tree, q[:2])
        nb, nq = _best(lambda: build_kdtree(p)), _best(lambda: knn_batch(tree, q, 5, 0.0175))
        ck = cKDTree(p)
        cb, cq = _best(lambda: cKDTree(p)), _best(lambda: ck.query(q, k=5, distance_upper_bound=0.0175))
        row = f"| {n} | {nb * 1e3:.1f} | {nq * 1e3:.2f} | {cb * 1e3:.1f} | {cq * 1e3:.2f}"
        if PyKD is not None:
            pk = PyKD(p)
            pb, pq = _best(lambda: PyKD(p)), _best(lambda: pk.query(q, k=5, distance_upper_bound=0.0175))
            row += f" | {pb * 1e3:.1f} | {pq * 1e3:.2f} |"
        else:
            row += " | - | - |"
        print(row, flush=True)


def frontend_table(path: str | None, n_events: int, skip: int = 0) -> None:
    from panoscan.format import Scene

    if path is None:
        import tempfile

        from benchmark.testing import make_tiny_dataset

        root = make_tiny_dataset(tempfile.mkdtemp(), n_scenes=1, seed=7)
        path = str(root / "scenes" / "tiny0000.h5")
    with Scene(path) as s:
        ev = s.events()[skip:skip + n_events]
        cam = s.camera
    run(ev[:20000], cam)  # compile / load the numba cache
    print(f"\n## front-end on {len(ev)} events of {path}")
    print("| config | frames | frames / CPU-s | frames / wall-s | track CPU ms / frame | rebuilds | rebuild ms each "
          "| tree points (mean) | searches / frame | iterations / frame |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, cfg in (("frame_events 500", {"frame_events": 500}), ("frame_events 1000", {"frame_events": 1000}),
                       ("default (1500)", {}), ("frame_events 3000", {"frame_events": 3000}),
                       ("1500, re-search every iteration (EROAM)", {"reassociate_deg": 0.0})):
        r = run(ev, cam, cfg)
        st = r.stats
        print(f"| {label} | {st['frames']} | {st['frames_per_cpu_s']:.0f} | {st['frames'] / st['wall_s']:.0f} | "
              f"{st['track_cpu_s'] / st['frames'] * 1e3:.3f} | {st['tree_rebuilds']} | "
              f"{st['rebuild_s'] / max(st['tree_rebuilds'], 1) * 1e3:.1f} | {st['tree_points_mean']:.0f} | "
              f"{st['mean_associations']:.2f} | {st['mean_iterations']:.2f} |", flush=True)


def map_size_table() -> None:
    from panoscan.geometry import so3_exp

    rng = np.random.default_rng(1)
    print("\n## one 1500-event frame against maps of growing size (synthetic arcs; CPU ms, best of 5)")
    print("| map points | ICP (search once) | ICP (search every iteration) |")
    print("|---|---|---|")
    R = so3_exp(np.radians([0.05, -0.1, 0.03]))
    for n_arcs in (25, 100, 400, 1600):
        pts = []
        for _ in range(n_arcs):
            c = rng.normal(size=3) * [0.5, 0.3, 0.0] + [0, 0, 1.0]
            c /= np.linalg.norm(c)
            a = rng.normal(size=3)
            a -= a.dot(c) * c
            a /= np.linalg.norm(a)
            s = np.linspace(-0.15, 0.15, 200)[:, None]
            pts.append(c * np.cos(s) + a * np.sin(s))
        p = np.concatenate(pts)
        tree = build_kdtree(p)
        b = p[rng.choice(len(p), 1500, replace=False)] @ R
        icp_align(b, np.eye(3), tree)
        once = _best(lambda: icp_align(b, np.eye(3), tree, reassociate_rad=np.radians(0.1),
                                       neighbour_radius_rad=np.radians(1.0)))
        every = _best(lambda: icp_align(b, np.eye(3), tree, reassociate_rad=0.0, neighbour_radius_rad=np.radians(1.0)))
        print(f"| {len(p)} | {once * 1e3:.2f} | {every * 1e3:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=None)
    ap.add_argument("--events", type=int, default=3_000_000)
    ap.add_argument("--skip", type=int, default=2_000_000, help="events skipped at the start")
    ap.add_argument("--frontend-only", action="store_true")
    args = ap.parse_args()
    if not args.frontend_only:
        kdtree_table()
        map_size_table()
    frontend_table(args.scene, args.events, args.skip)


if __name__ == "__main__":
    main()
