"""ES-ICP accuracy on generated scenes with ground truth: rotation RMSE after the global gauge fit, drift.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python tests/perf/eval_es_icp.py SCENE.h5 [...] [--out DIR]

Per scene (one JSON line): ``rmse_global_deg`` (benchmark.metrics.trajectory.rotation_errors, align
global), its 90th percentile and maximum, the ground truth's travelled angle over the estimate's span, the
end-to-start drift (the angle between the estimated and true body-frame rotation from the first to the last
frame, ``q0^-1 q_end``: gauge-free) and that drift per 360 deg travelled, frames, failed frames, frames per
CPU-second. ``--out`` saves each estimate (t_us, q) as .npz so other metrics can be computed later.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from baselines.es_icp import run
from benchmark.metrics.trajectory import rotation_errors
from panoscan.format import Scene
from panoscan.geometry import interpolate_quats, quat_angle, quat_conjugate, quat_multiply


def evaluate(path: Path, config: dict | None = None, out: Path | None = None) -> dict:
    """The figures of one scene (see the module docstring)."""
    with Scene(path) as s:
        gt = s.trajectory
        scan = (s.attrs.get("scan") or {}).get("preset")
        r = run(s, config=config)
    e = rotation_errors(r.t_us, r.q, *gt)
    qg = interpolate_quats(*gt, np.clip(r.t_us, gt[0][0], gt[0][-1]))
    travelled = float(np.degrees(np.sum(quat_angle(qg[:-1], qg[1:]))))
    rel_est = quat_multiply(quat_conjugate(r.q[0]), r.q[-1])
    rel_gt = quat_multiply(quat_conjugate(qg[0]), qg[-1])
    drift = float(np.degrees(quat_angle(rel_est, rel_gt)))
    eg = e["errors_global_deg"]
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / f"{path.parent.parent.name}_{path.stem}.npz", t_us=r.t_us, q=r.q)
    st = r.stats
    return {"scene": str(path), "scan": scan, "rmse_global_deg": round(float(e["rmse_global_deg"]), 4),
            "p90_deg": round(float(np.percentile(eg, 90)), 4), "max_deg": round(float(eg.max()), 4),
            "travelled_deg": round(travelled, 1), "end_to_start_drift_deg": round(drift, 4),
            "drift_per_360_deg": round(drift * 360.0 / max(travelled, 1e-9), 4), "frames": st["frames"],
            "failed": st["failed_frames"], "keyframes": st["keyframes"],
            "frames_per_cpu_s": round(st["frames_per_cpu_s"]), "map_points": st["map_points"],
            "tree_points_mean": round(st["tree_points_mean"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="folder for the estimated trajectories (.npz)")
    ap.add_argument("--config", default="{}", help="EsIcpConfig fields as JSON")
    args = ap.parse_args()
    for p in args.scenes:
        print(json.dumps(evaluate(p, json.loads(args.config), args.out)), flush=True)


if __name__ == "__main__":
    main()
