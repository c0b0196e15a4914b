"""Generate a PanoScan dataset: panoramas -> rotation scans -> rendered views -> events -> scene files.

Presets: ``paper`` (4370 scenes, test 50, val 10 %, dvxplorer, mixed scans at 10-30 deg/s, threshold
diversity, procedural worlds, GT 512 x 1024), ``quick`` (a few scenes in minutes: ``make demo``) and ``tiny``
(seconds, for tests). Options given on the command line replace the preset's values. Rerunning the same
command resumes: complete scenes are kept, partial ones redone. A run whose estimated size exceeds the free
space of --out's filesystem is refused before its first scene (--force overrides). Exit code 1 when any
scene failed.

Examples:
  panoscan generate --out data/panoscan --preset paper --workers 2
  panoscan generate --out data/quick --preset quick --source folder:~/panoramas --scan yaw-pitch-rows
  panoscan generate --out data/big --scheduler tcp://10.0.0.5:8786
  panoscan generate --out data/panoscan --preset paper --dry-run
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import tempfile
from collections.abc import Iterator

from panoscan.cli._out import emit, say, table
from panoscan.pipeline.execution import current_threads, threads_limited, worker_threads

NAME = "generate"
HELP = "generate a PanoScan dataset (resumable, deterministic, parallel, Dask)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan generate``."""
    p.add_argument("--out", required=True, help="dataset folder (created; resumed when it exists)")
    p.add_argument("--preset", default="paper", help="paper | quick | e2pano-train | tiny (default paper)")
    p.add_argument("--n", type=int, help="number of scenes")
    p.add_argument("--source", help="procedural | synthetic | folder:PATH")
    p.add_argument("--source-arg", action="append", metavar="KEY=VALUE", default=[],
                   help="scene-source config override (repeatable), e.g. height=1024")
    p.add_argument("--skip-bad", action="store_true", dest="skip_bad",
                   help="with --source folder:PATH, skip unreadable, non-2:1 or non-finite panorama files (each "
                        "named in the scene's source record) instead of failing (= --source-arg skip_bad=true)")
    p.add_argument("--sensor", help="camera OPTICS preset: size, intrinsics, lens (dvxplorer, davis346, davis240, gen4, "
                                    "dvs128) or pinhole:WxH:FOV; the pixel circuit is --sim-preset's")
    p.add_argument("--scan", help="yaw-sweep | yaw-pitch-rows | handheld | mixed")
    p.add_argument("--scan-arg", action="append", metavar="KEY=VALUE", default=[],
                   help="scan preset override (repeatable), e.g. duration_s=5")
    p.add_argument("--renderer", help="remap | mitsuba")
    p.add_argument("--renderer-arg", action="append", metavar="KEY=VALUE", default=[])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sim-preset", help="one simulator PIXEL-MODEL preset for every scene: thresholds, noise, filters "
                                        "(ideal, clean, noisy, davis346, dvxplorer); a name shared with --sensor "
                                        "means that camera's pixel circuit here, not its optics")
    g.add_argument("--threshold-diversity", choices=("on", "off"),
                   help="draw thresholds/noise per scene (on) or use the clean preset (off)")
    p.add_argument("--sim-arg", action="append", metavar="KEY=VALUE", default=[],
                   help="simulator config override applied to every scene (repeatable)")
    p.add_argument("--test", type=int, dest="n_test", help="number of test scenes")
    p.add_argument("--val", type=float, dest="val_fraction", help="validation fraction of the other scenes")
    p.add_argument("--seed", type=int, help="global seed")
    p.add_argument("--gt-height", type=int, help="ground-truth panorama height (width = 2 x height)")
    p.add_argument("--max-px", type=float, dest="max_px",
                   help="largest image motion in pixels between two rendered frames (the preset's by default, "
                        "v2e's one pixel; 0.5 is ESIM's: twice the frames and the render cost for ~3x smaller "
                        "event-time errors: tests/perf/perf_sampling.py)")
    p.add_argument("--frames", action="store_true", help="also store the rendered frames in each scene file "
                                                          "(linear luminance, white = 1)")
    p.add_argument("--frame-every-ms", type=float, dest="frame_every_ms", metavar="MS",
                   help="with --frames, store only the first rendered frame of every MS milliseconds (with its time)")
    p.add_argument("--split", action="append", choices=("test", "train", "val"), dest="only_split",
                   help="generate only this split's scenes of the configuration (repeatable), each byte-identical "
                        "to the same scene of a full run; a later run adds the others")
    p.add_argument("--full-panoramas", action="store_true", dest="full_panoramas",
                   help="render every panorama in full (by default the procedural source renders in full only the "
                        "rows the scan sees, the rest as a preview outside the coverage mask)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.add_argument("--scheduler", help="Dask scheduler address, or local:K for a LocalCluster of K workers")
    p.add_argument("--dry-run", action="store_true",
                   help="calibrate on cuts of scene 0 (in CPU time) and print the estimated time and disk size, "
                        "with their expected ranges")
    p.add_argument("--force", action="store_true",
                   help="generate even when the estimated disk size exceeds the free space of --out's filesystem "
                        "(refused by default, before any scene is made)")
    p.add_argument("--profile", action="store_true", help="print the per-stage cost per scene at the end")


def _config(args: argparse.Namespace):  # noqa: ANN202 - returns GenerateConfig (lazy import)
    from panoscan.config import parse_overrides
    from panoscan.pipeline.generate import preset_config

    over = {}
    for key in ("n", "source", "sensor", "scan", "renderer", "n_test", "val_fraction", "seed", "gt_height",
                "max_px", "sim_preset"):
        val = getattr(args, key, None)
        if val is not None:
            over[key] = val
    if args.threshold_diversity is not None:
        over["threshold_diversity"] = args.threshold_diversity == "on"
    if args.frames:
        over["store_frames"] = True
    if getattr(args, "frame_every_ms", None) is not None:
        over["frame_every_ms"] = args.frame_every_ms
    if getattr(args, "full_panoramas", False):
        over["full_panoramas"] = True
    base = preset_config(args.preset)
    if "source" in over and over["source"] != base.source:
        base = dataclasses.replace(base, source_config={})  # the preset's source options belong to its source
    for flag, key in (("source_arg", "source_config"), ("scan_arg", "scan_overrides"),
                      ("renderer_arg", "renderer_config"), ("sim_arg", "sim_overrides")):
        extra = {k: _parse_value(v) for k, v in parse_overrides(getattr(args, flag)).items()}
        if extra:
            over[key] = {**getattr(base, key), **extra}
    if "source" in over and "source_config" not in over:
        over["source_config"] = base.source_config
    if getattr(args, "skip_bad", False):
        over["source_config"] = {**over.get("source_config", base.source_config), "skip_bad": True}
    if "n" in over and "n_test" not in over and base.n and base.n_test > int(over["n"]) >= 0:
        # --n below the preset's test count, without --test: the preset's test share scaled to --n (at least
        # one test scene), said in the run's first line. Only then: a dataset made with a larger --n keeps its
        # config (and resumes); --test sets it
        scaled = min(int(over["n"]), max(1, round(base.n_test * int(over["n"]) / base.n)))
        if scaled != base.n_test:
            over["n_test"] = scaled
            args.test_note = (f"; --test {scaled}: the preset's {base.n_test} test scenes of {base.n} scaled to "
                              f"--n {over['n']} (give --test to choose)")
    return preset_config(args.preset, **over)


def _parse_value(text: str):  # noqa: ANN202
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        if "," in text:
            return [_parse_value(t) for t in text.split(",")]
        return text


def run(args: argparse.Namespace) -> int:
    """Generate, resume, or estimate a dataset."""
    from panoscan.pipeline.execution import Executor
    from panoscan.pipeline.generate import generate

    cfg = _config(args)
    executor = Executor(workers=args.workers, scheduler=args.scheduler)
    command = "panoscan " + " ".join(getattr(args, "argv", []) or [])
    if args.dry_run:
        return _dry_run(args, cfg, executor)

    def start(disk) -> None:  # noqa: ANN001 - a DiskEstimate; every check has passed, nothing is written yet
        say(args, f"generating {cfg.n} scenes into {args.out} (preset {args.preset}, source {cfg.source}, "
                  f"sensor {cfg.sensor}, scan {cfg.scan}, renderer {cfg.renderer}){getattr(args, 'test_note', '')}"
                  + (f"; ~{_size(disk.total)} to write ({disk.how})" if disk.scenes else ""))

    # generate refuses a folder it cannot take, or a run that does not fit on its disk (unless --force),
    # before it calls start or writes anything
    report = generate(cfg, args.out, executor=executor, progress=not (args.quiet or args.json), command=command,
                      splits=getattr(args, "only_split", None), preset=args.preset, force=args.force,
                      on_start=start)
    recs = [r for r in report.manifest["scenes"].values() if r.get("scene_id") in set(report.done)]
    data = {"out": str(report.out_dir), "done": len(report.done), "skipped": len(report.skipped),
            "failed": report.failed, "redone": report.redone, "seconds": report.seconds,
            "counts": report.manifest["counts"]}
    if args.profile:
        data["profile"] = _profile(recs)
    lines = [f"done {len(report.done)}, kept {len(report.skipped)} complete, failed {len(report.failed)} "
             f"in {report.seconds:.1f} s; splits {report.manifest['counts']}",
             f"dataset: {report.out_dir} (manifest.json, DATASET.md, splits/, scenes/)"]
    if args.profile and recs:
        lines.append(_profile_table(recs))
    emit(args, data, "\n".join(lines))
    for sid, why in sorted(report.redone.items()):  # an existing file thrown away is news, even with --quiet
        print(f"REDONE {sid}: the existing file was not kept: {why}", file=sys.stderr)
    for sid, err in sorted(report.failed.items()):  # errors are printed even with --quiet / --json
        print(f"FAILED {sid}: {err}", file=sys.stderr)
    return 0 if report.ok else 1


def _profile(recs: list[dict]) -> dict:
    stages: dict[str, list[float]] = {}
    for r in recs:
        for k, v in (r.get("timings") or {}).items():
            stages.setdefault(k, []).append(float(v))
    return {k: sum(v) / len(v) for k, v in stages.items()}


def _profile_table(recs: list[dict]) -> str:
    """The stages' mean seconds a scene, their share, and per rendered frame and per event.

    The last two say how a stage scales: render and the simulator's per-pixel work with the frames (what
    ``--max-px`` sets), the simulator's walk and the writer with the events.
    """
    prof = _profile(recs)
    total = sum(prof.values()) or 1.0
    ev = sum(r.get("events", 0) for r in recs) / max(len(recs), 1)
    fr = sum(r.get("frames", 0) for r in recs) / max(len(recs), 1)
    by = sum(r.get("bytes", 0) for r in recs) / max(len(recs), 1)

    def row(name: str, v: float, share: str) -> list[str]:
        return [name, f"{v:.3f}", share, f"{1e3 * v / fr:.3f}" if fr else "-", f"{1e9 * v / ev:.1f}" if ev else "-"]

    rows = [row(k, v, f"{100 * v / total:.1f} %") for k, v in sorted(prof.items(), key=lambda kv: -kv[1])]
    rows.append(row("total", total, "100 %"))
    head = (f"per-stage cost, mean over {len(recs)} scene(s): {fr:.0f} frames, {ev / 1e6:.2f} M events, "
            f"{by / 1e6:.1f} MB ({by / max(ev, 1):.2f} B/event)")
    return head + "\n" + table(rows, ["stage", "seconds/scene", "share", "ms/frame", "ns/event"])


@contextlib.contextmanager
def _kernel_builds() -> Iterator[dict]:
    """Count the Dr.Jit kernels the block compiles and those it loads from Dr.Jit's disk cache.

    The dict is filled on exit (empty without Dr.Jit). A procedural world compiles kernels of its own; a
    calibration whose world came from the disk cache did not pay that, which the dry run then says.
    """
    import importlib.util

    out: dict = {}
    if importlib.util.find_spec("drjit") is None:
        yield out
        return
    import drjit as dr

    previous = dr.flag(dr.JitFlag.KernelHistory)
    dr.kernel_history()  # empties the history
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        yield out
    finally:
        jit = [h for h in dr.kernel_history() if h.get("type") == dr.KernelType.JIT]
        dr.set_flag(dr.JitFlag.KernelHistory, previous)
        built = [h for h in jit if not h.get("cache_hit")]
        out.update(compiled=len(built), from_disk_cache=sum(1 for h in jit if h.get("cache_hit") and h.get("cache_disk")),
                   compile_seconds=sum(h.get("codegen_time", 0.0) + h.get("backend_time", 0.0) for h in built) / 1e3)


def _dry_run(args: argparse.Namespace, cfg, executor) -> int:  # noqa: ANN001
    """Calibrate on scene 0 and print the time and disk estimate (panoscan.pipeline.generate_estimate)."""
    from panoscan.pipeline.generate import make_scene, pending_indices
    from panoscan.pipeline.generate_estimate import (
        SAMPLE_SCANS_DRY_RUN,
        calibrate,
        dry_run_estimate,
        sample_indices,
        scan_statistics,
    )

    pending = pending_indices(cfg, args.out)
    if not pending:
        emit(args, {"n": cfg.n, "pending": 0, "estimated_seconds": 0.0, "estimated_bytes": 0.0},
             f"nothing to do: all {cfg.n} scenes of {args.out} are listed complete in its manifest.json")
        return 0
    k = executor.parallelism
    threads = worker_threads(k) if k > 1 else None  # what each of k local tasks gets (None: all of them)
    limited = threads_limited(threads) if threads else contextlib.nullcontext()
    with tempfile.TemporaryDirectory(prefix="panoscan-dryrun-") as tmp, limited:
        cal = calibrate(cfg, tmp, threads=threads or current_threads(), make_scene=make_scene, kernels=_kernel_builds)
    frames, _ = scan_statistics(cfg, sample_indices(pending, SAMPLE_SCANS_DRY_RUN))
    est = dry_run_estimate(cal, frames, len(pending), k)
    data = {"n": cfg.n, **est}
    m = len(pending)
    if threads:
        where = (f"each of the {k} tasks on a core of its own, calibrated with the {threads} thread(s) each gets "
                 "here; tasks running at once also share memory bandwidth")
    else:
        where = "each task on a core of its own" + (
            f"; its {cal.threads} threads make a task faster where they scale, at best "
            f"{_duration(est['estimated_seconds'] / cal.threads)}" if cal.threads > 1 else "")
    if k > cal.cores:
        where += f"; {k} tasks on {cal.cores} cores take longer"
    lo_s, hi_s = est["seconds_per_scene_range"]
    lo_b, hi_b = est["bytes_per_scene_range"]
    lines = [
        f"calibrated on scene 0 ({cal.short['frames']} and {cal.long['frames']} of its {cal.full_frames} frames, "
        f"after a {cal.warmup['frames']}-frame warm-up): {cal.cpu_seconds:.1f} CPU-s ({cal.wall_seconds:.1f} s wall)",
        f"per scene: {est['frames_per_scene_mean']:.0f} frames (mean of {len(frames)} planned scans) x "
        f"{est['seconds_per_frame'] * 1e3:.2f} CPU-ms + {est['fixed_seconds_per_scene']:.2f} CPU-s fixed (panorama "
        f"{est['source_seconds_per_scene']:.2f}) = {est['seconds_per_scene']:.1f} CPU-s ({lo_s:.1f}-{hi_s:.1f}); "
        f"{est['events_per_scene'] / 1e6:.2f} M events x {est['bytes_per_event']:.2f} B = "
        f"{_size(est['bytes_per_scene'])} ({_size(lo_b)}-{_size(hi_b)})",
        (f"estimate for {cfg.n} scenes" if m == cfg.n else
         f"estimate for the {m} of {cfg.n} scenes not yet complete in {args.out}") +
        f" on {k} parallel task(s): {_duration(est['estimated_seconds'])} "
        f"({_duration(est['estimated_seconds_range'][0])}-{_duration(est['estimated_seconds_range'][1])}), "
        f"{_size(est['estimated_bytes'])} ({_size(est['estimated_bytes_range'][0])}-"
        f"{_size(est['estimated_bytes_range'][1])}) ({where})",
        "how: CPU time (not wall time) of the cuts; per-frame CPU and events scaled to the frames the scenes to "
        "make plan; ranges: the cuts' first and later frames' rates, and for one scene the 10th-90th percentile "
        "of the planned frames",
    ] + _kernel_note(cal.kernels)
    if est["busy"]:  # in the text, and on stderr beside --json (whose "busy" field holds it too)
        lines.append(f"WARNING: {est['busy']}")
        if args.json:
            print(f"WARNING: {est['busy']}", file=sys.stderr)
    emit(args, data, "\n".join(lines))
    return 0


def _kernel_note(kernels: dict) -> list[str]:
    """What the calibration's panorama paid in Dr.Jit kernel builds, which every new world pays."""
    if not kernels or not (kernels["compiled"] or kernels["from_disk_cache"]):
        return []
    cached, built = kernels["from_disk_cache"], kernels["compiled"]
    if cached:
        part = (f"{cached} of the panorama's {cached + built} Dr.Jit kernels came" if built else
                f"the panorama's {cached} Dr.Jit kernels came")
        extra = f" (the {built} built here, {kernels['compile_seconds']:.1f} s, are in it)" if built else ""
        return [f"{part} from the disk cache (~/.drjit): each new world compiles its own, which this estimate "
                f"leaves out{extra} (tests/perf/perf_generate.py measures it)"]
    return [f"includes {kernels['compile_seconds']:.1f} s of Dr.Jit kernel builds ({kernels['compiled']} kernels), "
            "as each new world pays"]


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _size(n_bytes: float) -> str:
    from panoscan.pipeline.generate_estimate import format_bytes

    return format_bytes(n_bytes)
