"""Forward (and forward + backward) times of the frozen encoders and the LPIPS losses, torch CPU.

For each encoder whose weights are installed (the others are listed as skipped), at the sizes the learned
methods use (1 x 3 x 128 x 256 and 1 x 3 x 256 x 512 by default), the median of ``--repeat`` runs after one
warm-up: inference (``torch.inference_mode``), the same in channels_last, and forward + backward to the
input (what a perceptual loss costs per training image). The ratio column compares with the VGG16 forward
at the same size measured in the same run.

    .venv/bin/python tests/perf/perf_encoders.py [--threads 1] [--repeat 3] [--sizes 128x256,256x512]
        [--encoders vgg16,alexnet,efficientnet_lite0,dinov2_vits14] [--clock wall|cpu] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from panoscan.provenance import provenance  # noqa: E402

_CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = time.perf_counter


def _time(fn, repeat: int) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        t0 = _clock()
        fn()
        runs.append(_clock() - t0)
    return statistics.median(runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", default="128x256,256x512")
    ap.add_argument("--encoders", default="vgg16,alexnet,efficientnet_lite0,dinov2_vits14")
    ap.add_argument("--losses", default="alex,vgg")
    ap.add_argument("--clock", choices=sorted(_CLOCK), default="wall",
                    help="wall time, or process CPU time (with --threads 1: the compute time even on a busy machine)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    global _clock
    _clock = _CLOCK[args.clock]

    import torch

    from benchmark.nn.encoders import build_encoder
    from benchmark.nn.losses import LPIPSLoss
    from panoscan.errors import MissingDependencyError

    torch.set_num_threads(args.threads)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    rows, skipped = [], {}
    base: dict[tuple[int, int], float] = {}
    for name in [e for e in args.encoders.split(",") if e]:
        try:
            enc = build_encoder(name)
        except MissingDependencyError as exc:
            skipped[name] = str(exc)
            continue
        for h, w in sizes:
            x = torch.rand(1, 3, h, w)

            def fwd(enc=enc, x=x):
                with torch.inference_mode():
                    enc(x)

            t_fwd = _time(fwd, args.repeat)
            encl = enc.to(memory_format=torch.channels_last)
            xcl = x.contiguous(memory_format=torch.channels_last)

            def fwd_cl(enc=encl, x=xcl):
                with torch.inference_mode():
                    enc(x)

            t_cl = _time(fwd_cl, args.repeat)
            enc.to(memory_format=torch.contiguous_format)

            def fwd_bwd(enc=enc, x=x):
                xx = x.clone().requires_grad_(True)
                sum(v.float().mean() for v in enc(xx).values()).backward()

            t_fb = _time(fwd_bwd, args.repeat)
            if name == "vgg16":
                base[(h, w)] = t_fwd
            rows.append({"what": f"encoder {name}", "size": f"{h}x{w}", "forward_s": t_fwd,
                         "forward_channels_last_s": t_cl, "forward_backward_s": t_fb})
    for net in [n for n in args.losses.split(",") if n]:
        try:
            loss = LPIPSLoss(net)
        except MissingDependencyError as exc:
            skipped[f"lpips_{net}"] = str(exc)
            continue
        for h, w in sizes:
            p, t = torch.rand(1, 1, h, w), torch.rand(1, 1, h, w)

            def lf(loss=loss, p=p, t=t):
                with torch.inference_mode():
                    loss(p, t)

            def lfb(loss=loss, p=p, t=t):
                pp = p.clone().requires_grad_(True)
                loss(pp, t).backward()

            rows.append({"what": f"LPIPSLoss {net}", "size": f"{h}x{w}", "forward_s": _time(lf, args.repeat),
                         "forward_channels_last_s": None, "forward_backward_s": _time(lfb, args.repeat)})
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.clock} clock, median of {args.repeat} "
          "after a warm-up")
    print(f"{'what':28s} {'size':>8s} {'fwd ms':>9s} {'fwd CL ms':>10s} {'fwd+bwd ms':>11s} {'fwd / vgg16':>11s}")
    for r in rows:
        hw = tuple(int(v) for v in r["size"].split("x"))
        ratio = r["forward_s"] / base[hw] if hw in base else float("nan")
        r["ratio_to_vgg16_forward"] = ratio
        cl = f"{1e3 * r['forward_channels_last_s']:10.1f}" if r["forward_channels_last_s"] else f"{'-':>10s}"
        print(f"{r['what']:28s} {r['size']:>8s} {1e3 * r['forward_s']:9.1f} {cl} "
              f"{1e3 * r['forward_backward_s']:11.1f} {ratio:11.2f}")
    for name, why in skipped.items():
        print(f"skipped {name}: {why}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "skipped": skipped, "threads": args.threads,
                                               "provenance": provenance()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
