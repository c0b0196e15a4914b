"""ES-ICP on the Event Camera Dataset rotation clips: its angular velocity against the clips' motion.txt.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/es_icp_ecd.py [../shared/data/events/ecd_rotation] [--frame-events N]

Each clip folder holds ``events.txt`` (``t[s] x y p``), ``calib.txt`` (DAVIS240C: ``fx fy cx cy k1 k2 p1 p2
k3``) and ``motion.txt`` (one body-frame angular velocity ``wx wy wz`` in rad/s over the clip: an IMU
estimate, not ground truth). The clips are 13-99 ms (20-30 k events), so ES-ICP tracks 13-20 frames; its
angular velocity is the least-squares slope of the body-frame rotation vectors ``log(q0^-1 q_i)`` against
time. Printed per clip: both vectors, the error norm, the relative magnitude error and the angle between
them. Not a benchmark score (bench never scores against an IMU estimate).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from baselines.es_icp import run
from panoscan.geometry import Camera, quat_conjugate, quat_multiply, quat_to_rotvec


def load_clip(folder: Path) -> tuple[np.ndarray, Camera, np.ndarray]:
    """Events (structured), the DAVIS240C camera of calib.txt and motion.txt's angular velocity."""
    from panoscan.events import EVENT_DTYPE

    raw = np.loadtxt(folder / "events.txt")
    ev = np.zeros(len(raw), dtype=EVENT_DTYPE)
    ev["t"] = np.rint(raw[:, 0] * 1e6).astype(np.int64)
    ev["x"], ev["y"] = raw[:, 1].astype(np.uint16), raw[:, 2].astype(np.uint16)
    ev["p"] = np.where(raw[:, 3] > 0, 1, -1)
    c = np.loadtxt(folder / "calib.txt")
    K = np.array([[c[0], 0.0, c[2]], [0.0, c[1], c[3]], [0.0, 0.0, 1.0]])
    cam = Camera(240, 180, K, "radtan", tuple(c[4:9]))
    return ev[np.argsort(ev["t"], kind="stable")], cam, np.loadtxt(folder / "motion.txt").reshape(3)


def omega_of(t_us: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Body-frame angular velocity (rad/s): slope of ``log(q0^-1 q_i)`` against time, through the origin."""
    rv = quat_to_rotvec(quat_multiply(quat_conjugate(q[:1]), q))
    dt = (t_us - t_us[0]) * 1e-6
    return (dt[:, None] * rv).sum(0) / (dt * dt).sum()


def main() -> None:
    """Print one JSON line per clip."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", default="../shared/data/events/ecd_rotation", type=Path)
    ap.add_argument("--frame-events", type=int, default=1500)
    args = ap.parse_args()
    for folder in sorted(p for p in args.root.iterdir() if (p / "events.txt").is_file()):
        ev, cam, w_imu = load_clip(folder)
        r = run(ev, cam, {"frame_events": args.frame_events})
        w = omega_of(r.t_us, r.q)
        err = w - w_imu
        ang = np.degrees(np.arccos(np.clip(w @ w_imu / (np.linalg.norm(w) * np.linalg.norm(w_imu)), -1, 1)))
        print(json.dumps({"clip": folder.name, "events": len(ev), "duration_ms": round((ev["t"][-1] - ev["t"][0]) / 1e3, 1),
                          "frames": r.stats["frames"], "failed": r.stats["failed_frames"],
                          "omega_es_icp": np.round(w, 4).tolist(), "omega_motion_txt": np.round(w_imu, 4).tolist(),
                          "error_norm_rad_s": round(float(np.linalg.norm(err)), 4),
                          "relative_magnitude_error": round(float(np.linalg.norm(w) / np.linalg.norm(w_imu) - 1), 4),
                          "angle_deg": round(float(ang), 2)}), flush=True)


if __name__ == "__main__":
    main()
