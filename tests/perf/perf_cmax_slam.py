"""CMax-SLAM + SMT cost: front-end events/s and how each stage grows with events and panorama size.

Synthetic data (point features on the sphere seen by a davis240-sized pinhole rotating at 28 deg/s
about y, the quick preset's sweep) so the script needs no dataset. Each stage is timed in CPU seconds
(``time.process_time``: on a shared machine wall time measures the neighbours) at several event counts
and panorama heights, and a log-log slope is fitted per stage (1 = linear growth).

    .venv/bin/python tests/perf/perf_cmax_slam.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _scan(n_events: int, duration: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from panoscan.geometry import quat_conjugate, quat_rotate, rotvec_to_quat

    rng = np.random.default_rng(seed)
    K = np.array([[199.0, 0.0, 120.0], [0.0, 199.0, 90.0], [0.0, 0.0, 1.0]])
    omega = np.array([0.0, np.radians(28.0), 0.0])
    d = rng.normal(size=(4000, 3))
    d[:, 1] *= 0.4
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.sort(rng.uniform(0, duration, 3 * n_events))
    f = rng.integers(0, len(d), len(t))
    c = quat_rotate(quat_conjugate(rotvec_to_quat(omega[None] * t[:, None])), d[f])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
        y = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
    ok = (c[:, 2] > 0) & (x > -0.5) & (x < 239.5) & (y > -0.5) & (y < 179.5)
    px = np.rint(np.stack([x[ok], y[ok]], axis=1))[:n_events]
    b = np.concatenate([(px - K[:2, 2]) / K[0, 0], np.ones((len(px), 1))], axis=1)
    return (t[ok][:n_events] * 1e6).astype(np.int64), b / np.linalg.norm(b, axis=1, keepdims=True), K


def _cpu(fn):
    c = time.process_time()
    out = fn()
    return time.process_time() - c, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = ap.parse_args()
    from baselines.cmax_slam import kernels, smt
    from baselines.cmax_slam.backend import run_backend
    from baselines.cmax_slam.frontend import run_frontend
    from baselines.cmax_slam.method import frontend_margin, packet_size

    rate = 1.3e6  # the quick preset's event rate
    sizes = [100_000, 200_000, 400_000] if args.quick else [250_000, 500_000, 1_000_000, 2_000_000]
    heights = [128, 256, 512] if args.quick else [128, 256, 512, 1024]
    # warm the numba caches
    t, b, K = _scan(20_000, 20_000 / rate)
    fe = run_frontend(t, b, K, (180, 240), n_events=5000)
    fp = np.ascontiguousarray(b[::50])
    run_backend(t, b, fe.t_us, fe.omega, fp, (128, 256))

    margin = frontend_margin(240, 180, -1)  # the plugin's default (23 px)
    rows = []
    for n in sizes:
        t, b, K = _scan(n, n / rate)
        cfe, fe = _cpu(lambda: run_frontend(t, b, K, (180, 240), n_events=packet_size(240, 180, 0.5),
                                            margin=margin))
        cbe, _ = _cpu(lambda: run_backend(t, b, fe.t_us, fe.omega, fp, (512, 1024)))
        rows.append(("events", n, {"front_end": cfe, "back_end": cbe}, n / cfe))
    for h in heights:
        t, b, K = _scan(sizes[0], sizes[0] / rate)
        fe = run_frontend(t, b, K, (180, 240), n_events=packet_size(240, 180, 0.5), margin=margin)
        cbe, _ = _cpu(lambda: run_backend(t, b, fe.t_us, fe.omega, fp, (h, 2 * h)))
        rng = np.random.default_rng(1)
        gu, gv = rng.normal(size=(h, 2 * h)), rng.normal(size=(h, 2 * h))
        cint, _ = _cpu(lambda: smt.poisson_periodic(gu, gv))
        m = len(t)
        u = rng.uniform(0, 2 * h, m).astype(np.float32)
        v = rng.uniform(0.3 * h, 0.7 * h, m).astype(np.float32)
        pix = rng.integers(0, 240 * 180, m)
        cmap, _ = _cpu(lambda: kernels.ekf_gradient_map(pix, t * 1e-6, np.ones(m), u, v, np.full(m, 40, np.float32),
                                                       np.zeros(m, np.float32), 240 * 180, h, 2 * h, 0.2, 1.0, 0.5,
                                                       1.0, 5e-4, 0.5))
        rows.append(("pano_height", h, {"back_end": cbe, "mapping": cmap, "integration": cint}, None))

    print("| sweep | value | stage | CPU s | front-end ev/CPU-s |")
    print("|---|---|---|---|---|")
    for kind, val, st, evs in rows:
        for k, s in st.items():
            print(f"| {kind} | {val} | {k} | {s:.3f} | {'' if evs is None or k != 'front_end' else f'{evs / 1e6:.3f} M'} |")
    print("\nlog-log slopes (d log cost / d log size):")
    for kind in ("events", "pano_height"):
        sel = [r for r in rows if r[0] == kind]
        for stage in sel[0][2]:
            x = np.log([r[1] for r in sel])
            y = np.log([max(r[2][stage], 1e-6) for r in sel])
            print(f"  {stage:12s} vs {kind:11s}: {np.polyfit(x, y, 1)[0]:.2f}")


if __name__ == "__main__":
    main()
