"""Look at scenes: a contact sheet of a scene source's panoramas (``--source``), or a scene file.

``panoscan inspect --source procedural --n 16 --out sheet.png`` renders the first N panoramas of a source
(indices 0..N-1 with ``--seed``), tone-maps them (display luma of docs/FORMAT.md: sRGB of Y / y_white, in
colour) and writes a labelled grid PNG. ``panoscan inspect SCENE.h5 [--out PNG]`` writes a scene file's
contact sheet: GT luma, coverage mask, the event-count panorama (events mapped to the sphere with the stored
trajectory and calibration: it must line up with the GT's edges), the events on the sensor, the event rate,
stored frames if any, and the trajectory; a file without ground truth (a real capture, an events-only file)
gets the panels it has data for.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from panoscan.cli._out import emit, say
from panoscan.errors import PanoScanError

NAME = "inspect"
HELP = "contact sheet of a scene source's panoramas (--source), or inspect a scene file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan inspect``."""
    p.add_argument("path", nargs="?", default=None, metavar="SCENE.h5",
                   help="a scene file: write its contact sheet (default ./SCENE.png)")
    p.add_argument("--source", default=None, metavar="SPEC",
                   help="a scene source: 'procedural' or NAME[:ARG] of the scenes registry")
    p.add_argument("--n", type=int, default=16, help="number of panoramas (indices 0..N-1)")
    p.add_argument("--seed", type=int, default=0,
                   help="global seed: panorama i is the one `panoscan generate --seed S` makes for scene i, given "
                        "the same source options (e.g. --height 128 for the tiny preset's panoramas)")
    p.add_argument("--out", default=None, metavar="PNG",
                   help="where to write the sheet (default: contact_sheet.png, or SCENE.png for a scene file)")
    p.add_argument("--height", type=int, default=256,
                   help="panorama rows for sources with a height option (procedural, synthetic); width is 2x")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel for rendering sources")
    p.add_argument("--cols", type=int, default=4, help="tiles per row")
    p.add_argument("--tile-width", type=int, default=None, help="tile width in pixels (default 2 x height)")
    p.add_argument("--source-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="a source config override (repeatable), e.g. families=1,0,0")


def _source_overrides(spec: str, args: argparse.Namespace) -> dict:
    from panoscan import registry
    from panoscan.config import parse_overrides

    overrides: dict = dict(parse_overrides(args.source_arg))
    try:
        cls = registry.get("scenes", spec.partition(":")[0])
    except PanoScanError:
        raise
    cfg = getattr(cls, "Config", None)
    fields = {f.name for f in dataclasses.fields(cfg)} if cfg is not None and dataclasses.is_dataclass(cfg) else set()
    if "height" in fields:
        overrides.setdefault("height", args.height)
    if "spp" in fields and args.spp is not None:
        overrides.setdefault("spp", args.spp)
    return overrides


def run(args: argparse.Namespace) -> int:
    """Write a contact sheet of a source's panoramas."""
    if args.path is not None:
        if args.source:
            raise PanoScanError("inspect: give a scene file or --source SPEC, not both")
        from panoscan.pipeline.inspect_scene import scene_contact_sheet

        out, facts = scene_contact_sheet(args.path, args.out)
        # the sheet's figure (share of the sphere, solid-angle weighted), not the share of equirect pixels
        cover = (f"coverage {100 * facts['coverage_sphere']:.1f} % of the sphere"
                 if facts.get("coverage_sphere") is not None
                 else f"{facts.get('content', 'scene')} file, no ground truth")
        frames = f", {facts['frames_shown']} frames shown" if facts.get("frames_shown") else ""
        emit(args, {"out": str(out), **facts}, f"wrote {out} ({facts['events']:,} events, {cover}{frames})")
        return 0
    if not args.source:
        raise PanoScanError("inspect: give a scene file or --source SPEC (e.g. --source procedural)")
    if args.n < 1:
        raise PanoScanError(f"inspect: --n must be >= 1, got {args.n}")
    if args.height < 4 or args.height % 2:
        raise PanoScanError(f"inspect: --height must be an even number >= 4, got {args.height}")
    import numpy as np

    from panoscan.pipeline.contact_sheet import make_grid, write_png
    from panoscan.pipeline.generate import scene_seeds
    from renderers.color import srgb_encode
    from renderers.sources import open_source

    source = open_source(args.source, **_source_overrides(args.source, args))
    try:
        total = len(source)  # type: ignore[arg-type]
    except TypeError:
        total = None
    n = args.n if total is None else min(args.n, int(total))
    if n < 1:
        raise PanoScanError(f"inspect: source {args.source!r} has no panoramas")
    images, labels, rows = [], [], []
    bar = None
    if not args.quiet and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="panoramas", unit="pano")
    for i in range(n):
        t0 = time.perf_counter()
        pano = source.panorama(i, scene_seeds(args.seed, i)["source"])  # type: ignore[attr-defined]
        dt = time.perf_counter() - t0
        lin = pano.rgb if pano.rgb is not None else pano.luminance
        disp = srgb_encode(np.clip(np.asarray(lin, np.float64) / max(pano.y_white, 1e-12), 0.0, 1.0))
        images.append(disp)
        family = pano.meta.get("family", "")
        labels.append(f"{i}: {pano.id}" + (f" ({family})" if family and family not in pano.id else ""))
        rows.append({"index": i, "id": pano.id, "family": family, "sha256": pano.sha256,
                     "y_white": pano.y_white, "shape": list(pano.shape), "seconds": round(dt, 3)})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    sheet = make_grid(images, labels, cols=args.cols, tile_width=args.tile_width or 2 * args.height)
    out = write_png(args.out or "contact_sheet.png", sheet)
    emit(args, {"out": str(out), "size": [int(sheet.shape[1]), int(sheet.shape[0])], "seed": args.seed,
                "source": args.source, "panoramas": rows},
         f"wrote {out} ({sheet.shape[1]} x {sheet.shape[0]}, {n} panoramas)")
    say(args, "  " + ", ".join(f"{r['id']} {r['seconds']:.1f}s" for r in rows[:4]) + (" ..." if n > 4 else ""))
    return 0
