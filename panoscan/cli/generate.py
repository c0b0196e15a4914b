"""Generate a PanoScan dataset: panoramas -> rotation scans -> rendered views -> events -> scene files.

Presets: ``paper`` (4370 scenes, test 50, val 10 %, dvxplorer, mixed scans at 10-30 deg/s, threshold
diversity, procedural worlds, GT 512 x 1024), ``quick`` (a few scenes in minutes: ``make demo``) and ``tiny``
(seconds, for tests). Options given on the command line replace the preset's values. Rerunning the same
command resumes: complete scenes are kept, partial ones redone. Exit code 1 when any scene failed.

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
import time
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
                   help="calibrate on one small scene and print the estimated time and disk size")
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
    from panoscan.pipeline.generate import generate, pending_indices

    cfg = _config(args)
    executor = Executor(workers=args.workers, scheduler=args.scheduler)
    command = "panoscan " + " ".join(getattr(args, "argv", []) or [])
    if args.dry_run:
        return _dry_run(args, cfg, executor)
    pending_indices(cfg, args.out)  # refuses a folder it cannot take before anything is printed or written
    say(args, f"generating {cfg.n} scenes into {args.out} (preset {args.preset}, source {cfg.source}, "
              f"sensor {cfg.sensor}, scan {cfg.scan}, renderer {cfg.renderer}){getattr(args, 'test_note', '')}")
    report = generate(cfg, args.out, executor=executor, progress=not (args.quiet or args.json), command=command,
                      splits=getattr(args, "only_split", None), preset=args.preset)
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
    import numpy as np

    from panoscan.pipeline.generate import iter_expected_frames, make_scene, pending_indices

    pending = pending_indices(cfg, args.out)
    if not pending:
        emit(args, {"n": cfg.n, "pending": 0, "estimated_seconds": 0.0, "estimated_bytes": 0.0},
             f"nothing to do: all {cfg.n} scenes of {args.out} are listed complete in its manifest.json")
        return 0
    k = executor.parallelism
    threads = worker_threads(k) if k > 1 else None  # what each of k local tasks gets (None: all of them)
    limited = threads_limited(threads) if threads else contextlib.nullcontext()
    with tempfile.TemporaryDirectory(prefix="panoscan-dryrun-") as tmp, limited:
        full = next(iter_expected_frames(cfg, [0]))
        n_a = max(2, min(full, 240))
        n_b = max(1, n_a // 2)
        t0 = time.perf_counter()
        with _kernel_builds() as kernels:  # a warm-up cut: the panorama (kept for the cuts) and first calls
            rec_w = make_scene(cfg, 0, tmp, max_frames=max(1, n_b // 4))
        rec_b = make_scene(cfg, 0, tmp, max_frames=n_b)
        rec_a = make_scene(cfg, 0, tmp, max_frames=n_a)
        calib_s = time.perf_counter() - t0
    per_frame_keys = ("render", "simulate", "write")

    def frame_cost(rec: dict) -> float:
        return sum(rec["timings"].get(k, 0.0) for k in per_frame_keys)

    df = max(rec_a["frames"] - rec_b["frames"], 1)
    s_frame = max((frame_cost(rec_a) - frame_cost(rec_b)) / df, frame_cost(rec_a) / rec_a["frames"] * 0.5)
    # per-scene stages from the last cut, but the panorama's cost from the warm-up (the cuts reuse it); the
    # per-frame cost from the two timed cuts, both past the first calls (kernel loads, first-touch memory)
    fixed = {name: v for name, v in rec_a["timings"].items() if name not in per_frame_keys and name != "setup"}
    fixed["source"] = max(r["timings"].get("source", 0.0) for r in (rec_w, rec_b, rec_a))
    s_fixed = sum(fixed.values())
    b_frame = max((rec_a["bytes"] - rec_b["bytes"]) / df, 0.0)
    b_fixed = max(rec_a["bytes"] - b_frame * rec_a["frames"], 0.0)
    m = len(pending)
    sample = sorted({pending[i] for i in np.linspace(0, m - 1, num=min(m, 64)).astype(int).tolist()})
    frames = np.array(list(iter_expected_frames(cfg, sample)), dtype=float)
    mean_frames = float(frames.mean())
    per_scene_s = s_fixed + s_frame * mean_frames
    per_scene_b = b_fixed + b_frame * mean_frames
    total_s = per_scene_s * m / k
    data = {
        "n": cfg.n, "pending": m, "parallel_tasks": k, "calibration_seconds": calib_s,
        "frames_per_scene_mean": mean_frames, "seconds_per_frame": s_frame, "fixed_seconds_per_scene": s_fixed,
        "seconds_per_scene": per_scene_s, "bytes_per_scene": per_scene_b,
        "estimated_seconds": total_s, "estimated_bytes": per_scene_b * m,
        "calibration_stages": rec_a["timings"], "calibration_stages_first": rec_w["timings"],
        "calibration_threads": threads or current_threads(),
        "source_seconds_per_scene": fixed["source"], "kernels": kernels or None,
    }
    where = (f"calibrated in this process with the {threads} thread(s) each of the {k} tasks gets here; tasks "
             "running at once also share memory bandwidth, so treat it as a lower bound") if threads else (
             "calibrated with all of this machine's threads in one process" + (
                 "; parallel tasks share cores, so treat it as a lower bound" if k > 1 else ""))
    text = "\n".join([
        f"calibrated on scene 0 ({rec_b['frames']} and {rec_a['frames']} of its {full} frames, after a "
        f"{rec_w['frames']}-frame warm-up) in {calib_s:.1f} s",
        f"per scene: {mean_frames:.0f} frames x {s_frame * 1e3:.2f} ms + {s_fixed:.2f} s fixed (panorama "
        f"{fixed['source']:.2f} s) = {per_scene_s:.1f} s of one task, {_size(per_scene_b)}",
        (f"estimate for {cfg.n} scenes" if m == cfg.n else
         f"estimate for the {m} of {cfg.n} scenes not yet complete in {args.out}") +
        f" on {k} parallel task(s): {_duration(total_s)}, {_size(per_scene_b * m)} ({where})",
    ] + _kernel_note(kernels))
    emit(args, data, text)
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
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.2f} {unit}"
    return f"{n_bytes:.0f} B"
