"""EPBA / EMBA against their own front-end on generated scenes (GT known): rotation RMSE, photometric error,
PSNR / SSIM / LPIPS (gauge-aligned with the method's own trajectory; also with affine alignment), and
``gray``'s scores on the same pixels.

The front-end's row uses the same events and active pixels with the rotations fixed (a map-only solve), so
the two rows differ only by the joint refinement. The photometric error is the RMS of the method's own
residuals over its valid pairs.

    nice -n 10 .venv/bin/python tests/perf/eval_epba.py /work/data/quick20 scene_000000 scene_000003 \
        --methods epba emba --budget 500000 --out /tmp/epba_eval.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _scores(luma, mask, traj, gt, gm, gt_traj):
    from benchmark.gauge import align_to_gt
    from benchmark.metrics.full_reference import align, psnr, ssim
    from benchmark.metrics.trajectory import rotation_errors
    from panoscan import registry

    lp = registry.get("metrics", "lpips")
    L, Mk = align_to_gt(luma, mask, traj, gt_traj)[:2]
    m = Mk & gm
    out = {"rot_rmse_deg": rotation_errors(traj[0], traj[1], gt_traj[0], gt_traj[1])["rmse_global_deg"],
           "mask_frac_of_gt": float(m.sum() / max(gm.sum(), 1))}
    out["psnr"], out["ssim"], out["lpips"] = psnr(L, gt, m), ssim(L, gt, m), float(lp.fn(L, gt, mask=m))
    La = align(L, gt, m, "affine")
    La = np.clip(La[0] if isinstance(La, tuple) else La, 0, 1)
    out["psnr_affine"], out["ssim_affine"] = psnr(La, gt, m), ssim(La, gt, m)
    g = np.full_like(gt, 0.5)
    out["gray_psnr"], out["gray_ssim"], out["gray_lpips"] = psnr(g, gt, m), ssim(g, gt, m), float(lp.fn(g, gt, mask=m))
    return out


def _cached_front_end(path: Path):
    """The plugins' front-end, run once per scene and cached in /tmp (a script-only shortcut)."""
    from baselines.epba import plugin

    orig = plugin.front_end_trajectory

    def cached(name, scene):
        f = Path(f"/tmp/fe_{name}_{path.stem}.npz")
        if f.exists():
            z = np.load(f)
            return z["t"], z["q"]
        t0 = time.perf_counter()
        t, q = orig(name, scene)
        np.savez(f, t=t, q=q, s=time.perf_counter() - t0)
        return t, q

    plugin.front_end_trajectory = cached
    return orig


def run_scene(path: Path, method: str, budget: int, verbose: bool, extra_cfg: dict) -> dict:
    from baselines.epba import plugin
    from baselines.epba import solve as S
    from benchmark.api import Scene
    from panoscan import registry
    from panoscan.format import Scene as SceneFile

    with SceneFile(path) as f:
        gt, gm, gt_traj = np.asarray(f.gt_luma, np.float32), np.asarray(f.gt_mask, bool), f.trajectory
        shape = gt.shape
    orig = _cached_front_end(path)
    cls = registry.get("methods", method)
    m = cls({"event_budget": budget, "verbose": verbose, **extra_cfg})
    cfg = m.config
    rows = {}
    alpha = 0.0
    with Scene(path, pano_shape=shape, method_name=method) as sc:
        t0 = time.perf_counter()
        pb, R0, act, extra = m._prepare(sc)
        if method == "emba":
            alpha = cfg.alpha * (pb.ev.n / max(pb.ev.n_total, 1) if cfg.alpha_per_event else 1.0)
        # front-end row: map only
        ekw = {"cg_tol": cfg.cg_tol, "cg_maxiter": cfg.cg_maxiter, "precond": cfg.precond} if method == "epba" else {}
        opts0 = cfg.lm_options(fix_rotations=True, **ekw)
        ts = time.perf_counter()
        if method == "epba":
            r0 = S.epba_solve(pb, R0, act, opts0, gauge=cfg.gauge, smooth=cfg.smooth)
            logmap0 = r0.map
        else:
            r0 = S.emba_solve(pb, R0, act, opts0, alpha=alpha)
            logmap0 = S.poisson_periodic(r0.map)
        t_map_only = time.perf_counter() - ts
        rec0 = m._finish(sc, pb, r0, logmap0, dict(extra)).validated(shape)
        rows["front_end"] = {**_scores(rec0.luma, rec0.mask, rec0.trajectory, gt, gm, gt_traj),
                             "photometric_rms": r0.rms, "map_only_s": t_map_only}
        ts = time.perf_counter()
        with m.stage("optimise"):
            if method == "epba":
                r1 = S.epba_solve(pb, R0, act, cfg.lm_options(**ekw), gauge=cfg.gauge, smooth=cfg.smooth)
                logmap1 = r1.map
            else:
                r1 = S.emba_solve(pb, R0, act, cfg.lm_options(), alpha=alpha)
                with m.stage("poisson"):
                    logmap1 = S.poisson_periodic(r1.map)
        rec1 = m._finish(sc, pb, r1, logmap1, dict(extra)).validated(shape)
        # the front-end's photometric error evaluated by the refined map's residual definition is r0.rms
        rows["refined"] = {**_scores(rec1.luma, rec1.mask, rec1.trajectory, gt, gm, gt_traj),
                           "photometric_rms": r1.rms, "lm": r1.summary()}
        rows["stages_s"] = {k: round(v, 2) for k, v in m.stage_timings.items()}
        rows["total_s"] = time.perf_counter() - t0
        rows["extra"] = extra
        fe = Path(f"/tmp/fe_{cfg.front_end}_{path.stem}.npz")
        rows["front_end_s"] = float(np.load(fe)["s"]) if fe.exists() else None
        np.save(f"/tmp/epba_eval_{path.stem}_{method}_{budget}.npy", np.stack([rec0.luma, rec1.luma]))
    plugin.front_end_trajectory = orig
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--methods", nargs="+", default=["epba"])
    ap.add_argument("--budget", type=int, nargs="+", default=[500_000])
    ap.add_argument("--set", nargs="*", default=[], help="config overrides key=value (JSON values)")
    ap.add_argument("--out", default="/tmp/epba_eval.json")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args()
    extra = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    results = json.loads(Path(a.out).read_text()) if Path(a.out).exists() else {}
    for sc in a.scenes:
        for meth in a.methods:
            for b in a.budget:
                key = f"{sc}/{meth}/{b}/{json.dumps(extra, sort_keys=True)}"
                print("==", key, flush=True)
                res = run_scene(Path(a.data) / "scenes" / f"{sc}.h5", meth, b, a.verbose, extra)
                results[key] = res
                fe, rf = res["front_end"], res["refined"]
                print(f"   front-end rot {fe['rot_rmse_deg']:.3f} deg phot {fe['photometric_rms']:.4f} "
                      f"psnr {fe['psnr']:.2f} | refined rot {rf['rot_rmse_deg']:.3f} phot {rf['photometric_rms']:.4f} "
                      f"psnr {rf['psnr']:.2f} ssim {rf['ssim']:.3f} lpips {rf['lpips']:.3f} affine "
                      f"{rf['psnr_affine']:.2f}/{rf['ssim_affine']:.3f} | gray {rf['gray_psnr']:.2f}/"
                      f"{rf['gray_ssim']:.3f}/{rf['gray_lpips']:.3f} | {res['stages_s']} total {res['total_s']:.0f}s",
                      flush=True)
                Path(a.out).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
