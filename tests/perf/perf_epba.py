"""Cost of one EPBA / EMBA LM iteration and its growth with events, active pixels and map size.

Synthetic problems (baselines.epba.synthetic: a yaw sweep, a smooth map, exact residuals) of growing event
count at a fixed map, then of growing map size at a fixed event count. One iteration = a linearisation
(projection, residuals, Jacobians: what evaluates a trial too) + one step: EPBA's block-Jacobi PCG with a
fixed number of CG iterations (``--cg``, so steps are comparable), EMBA's Schur assembly + Cholesky + back
substitution. Times are the best of ``--repeat``; ratios are against the first row of each sweep (same run).

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python tests/perf/perf_epba.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _best(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def measure(n_events: int, H: int, cg: int, repeat: int) -> dict:
    from baselines.epba import solve as S
    from baselines.epba.synthetic import make_synthetic, perturb

    syn = make_synthetic(n_events=n_events, H=H, W=2 * H, sensor=(60, 80), hfov_deg=60.0, duration_s=2.0,
                         speed_dps=40.0, dt_knot=0.05, seed=0)
    pb = syn.problem
    act = S.active_pixels(S.project_events(pb, syn.R_true)[0], pb.shape, 5)
    R0 = perturb(syn.R_true, 0.2, np.random.default_rng(1))
    M0 = np.where(act >= 0, syn.M_true, 0.0)
    kvar, nr = S._kvar(len(pb.knots_us), False)
    opts = S.LMOptions(cg_tol=1e-30, cg_maxiter=cg)
    lin = S.epba_evaluate(pb, R0, M0, act)
    t_lin = _best(lambda: S.epba_evaluate(pb, R0, M0, act), repeat)
    t_step = _best(lambda: S.epba_step(pb, lin, act, kvar, nr, 1e-3, opts, 0.0), repeat)
    G0 = np.zeros((*act.shape, 2))
    elin = S.emba_evaluate(pb, R0, G0, act)
    t_elin = _best(lambda: S.emba_evaluate(pb, R0, G0, act), repeat)
    t_estep = _best(lambda: S.emba_step(pb, elin, kvar, nr, 5.0, 1e-3), repeat)
    return {"events": n_events, "pairs": len(lin["pairs"]), "active": int((act >= 0).sum()), "map": f"{H}x{2 * H}",
            "knots": len(pb.knots_us), "epba_lin": t_lin, "epba_step": t_step, "epba_iter": t_lin + t_step,
            "emba_lin": t_elin, "emba_step": t_estep, "emba_iter": t_elin + t_estep}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, nargs="+", default=[50_000, 100_000, 200_000, 400_000])
    ap.add_argument("--maps", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--map-events", type=int, default=200_000)
    ap.add_argument("--cg", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    measure(20_000, 32, 5, 1)  # compile
    hdr = (f"{'events':>8} {'pairs':>8} {'active':>7} {'map':>8} | {'epba it s':>9} {'lin':>6} {'step':>6} "
           f"{'x':>5} | {'emba it s':>9} {'lin':>6} {'step':>6} {'x':>5}")
    for title, rows in (("growth with events (map 128 x 256)", [(n, 128) for n in a.events]),
                        (f"growth with map size ({a.map_events} events)", [(a.map_events, h) for h in a.maps])):
        print(title)
        print(hdr)
        base = None
        for n, h in rows:
            r = measure(n, h, a.cg, a.repeat)
            base = base or r
            print(f"{r['events']:>8} {r['pairs']:>8} {r['active']:>7} {r['map']:>8} | {r['epba_iter']:>9.3f} "
                  f"{r['epba_lin']:>6.3f} {r['epba_step']:>6.3f} {r['epba_iter'] / base['epba_iter']:>5.2f} | "
                  f"{r['emba_iter']:>9.3f} {r['emba_lin']:>6.3f} {r['emba_step']:>6.3f} "
                  f"{r['emba_iter'] / base['emba_iter']:>5.2f}", flush=True)
    print(f"(EPBA step = {a.cg} CG iterations, block-Jacobi preconditioned)")


if __name__ == "__main__":
    main()
