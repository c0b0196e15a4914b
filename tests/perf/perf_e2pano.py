"""E2Pano inference cost per stage: mapping, coverage, features, enhancement, reconstruction, resize.

Runs the ``e2pano-gtpose`` pipeline stages (the ES-ICP front-end is timed apart by tests/perf/perf_es_icp.py)
on the first N events of a scene, for several event counts and output sizes, and prints wall and CPU seconds
per stage, events/s of the mapping kernel (1 and 2 threads, against ``panoscan.geometry.event_map`` nearest
voting in the same run as the baseline) and the peak RSS.

    .venv/bin/python tests/perf/perf_e2pano.py /work/data/quick20/scenes/scene_000000.h5 \
        [--checkpoint builtin:cpu] [--events 250000 1000000] [--out 256x512 512x1024] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timed(fn, repeat: int):
    best_w, best_c, out = float("inf"), float("inf"), None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best_w = min(best_w, time.perf_counter() - w0)
        best_c = min(best_c, time.process_time() - c0)
    return out, best_w, best_c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--checkpoint", default="builtin:cpu")
    ap.add_argument("--events", type=int, nargs="+", default=[250_000, 1_000_000])
    ap.add_argument("--out", nargs="+", default=["256x512", "512x1024"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default="")
    args = ap.parse_args()

    import numba
    import torch

    from baselines.e2pano.features import network_inputs
    from baselines.e2pano.mapping import finalize, map_chunk
    from baselines.e2pano.plugin import E2PanoGTPose, resize_luma
    from panoscan.format import Scene as SceneFile
    from panoscan.geometry import coverage_mask, event_map

    torch.set_num_threads(args.threads)
    numba.set_num_threads(args.threads)
    m = E2PanoGTPose({"checkpoint": args.checkpoint})
    m.setup()
    net, mcfg = m._net, m._mcfg
    H, W = mcfg.shape
    with SceneFile(args.scene) as sf:
        ev_all = sf.events(None, None)
        t_us, q = sf.trajectory
        cam = sf.camera
    rows = []
    # warm-up (numba compile, torch kernels)
    map_chunk(ev_all[:10_000], cam, t_us, q, H, W, batch=mcfg.batch)
    event_map(ev_all[:10_000], cam, t_us, q, H, W, signed=True, bilinear=False)
    for n in args.events:
        ev = ev_all[:n]
        tq = (t_us, q)
        sums, w_map, c_map = _timed(lambda: map_chunk(ev, cam, tq[0], tq[1], H, W, batch=mcfg.batch), args.repeat)
        _, w_map1, _ = _timed(lambda: map_chunk(ev, cam, tq[0], tq[1], H, W, batch=mcfg.batch, threads=1),
                              args.repeat)
        _, w_ref, _ = _timed(lambda: event_map(ev, cam, tq[0], tq[1], H, W, signed=True, bilinear=False),
                             args.repeat)
        smap = finalize(sums, n)
        # the trajectory span of these events (coverage of what they saw)
        sel = (t_us >= ev["t"][0]) & (t_us <= ev["t"][-1])
        q_sel = q[sel] if sel.sum() >= 2 else q[:2]
        for out in args.out:
            oh, ow = (int(v) for v in out.split("x"))
            cov_map, w_cov, c_cov = _timed(lambda: coverage_mask(cam, q_sel, H, W), args.repeat)
            raw = {"polarity": smap.polarity, "count": smap.count, "motion": smap.motion, "V": smap.V,
                   "coverage": cov_map.astype(np.float32)}
            x, w_feat, c_feat = _timed(lambda: network_inputs(raw, percentile=m._percentile), args.repeat)
            batch = {k: torch.from_numpy(v)[None] for k, v in x.items()}
            with torch.inference_mode():
                enh, w_enh, c_enh = _timed(lambda: net.enhance(batch["ev"]), args.repeat)

                def rec():
                    e, net.enhance = net.enhance, None
                    try:
                        return net({**batch, "ev": enh})[0, 0].float().numpy()
                    finally:
                        net.enhance = e

                pred, w_rec, c_rec = _timed(rec, args.repeat)
            _, w_res, c_res = _timed(lambda: np.clip(resize_luma(pred, (oh, ow)), 0, 1), args.repeat)
            _, w_mask, c_mask = _timed(lambda: coverage_mask(cam, q_sel, oh, ow, max_step_px=1.0), args.repeat)
            total = w_map + w_cov + w_feat + w_enh + w_rec + w_res + w_mask
            row = {"events": n, "map": f"{H}x{W}", "out": out, "map_events_s": w_map, "map_events_cpu_s": c_map,
                   "map_Mev_s_2thr": n / w_map / 1e6, "map_Mev_s_1thr": n / w_map1 / 1e6,
                   "geometry_event_map_Mev_s": n / w_ref / 1e6, "coverage_s": w_cov, "features_s": w_feat,
                   "enhancement_s": w_enh, "reconstruction_s": w_rec, "resize_s": w_res, "mask_s": w_mask,
                   "total_s": total, "peak_rss_mb": _rss_mb()}
            rows.append(row)
            print(f"{n:>9d} ev  out {out:>9s}: map {w_map:.3f} s ({n / w_map / 1e6:.1f} Mev/s 2thr, "
                  f"{n / w_map1 / 1e6:.1f} 1thr; geometry.event_map {n / w_ref / 1e6:.1f}), coverage {w_cov:.3f}, "
                  f"features {w_feat:.3f}, enhancement {w_enh:.4f}, reconstruction {w_rec:.3f}, resize {w_res:.3f}, "
                  f"mask {w_mask:.3f}  = {total:.3f} s  (peak RSS {_rss_mb():.0f} MB)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
