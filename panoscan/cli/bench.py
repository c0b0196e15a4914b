"""Benchmark a registered method on a split of a dataset and write the result files.

Each scene runs in its own child process (``--workers`` at a time, ``--timeout`` seconds each); it is scored
with every applicable registered metric and written to RESULTS/<dataset>/<split>/<label>/<scene_id>.json
(label: the method's name, +@<alignment> unless the alignment is none), with its full-precision
reconstruction in reconstructions/<scene_id>.npz and a summary.json covering every scene of the split
scored with this configuration (a --scenes run adds to it). A rerun skips scenes already scored with the
same method, configuration, alignment and metric set on the same scene file (its sha256 from the dataset's
manifest.json is recorded in every result: a regenerated or different dataset of the same name is run
afresh); a scene whose metric failed (or scored with another alignment or metric set) is scored again from
its stored reconstruction without running the method. A metric that is undefined on a scene (NaN with its
reason, e.g. BRISQUE without a 64 x 64 valid rectangle) is a result: listed, not averaged, not rescored.
--rescore scores every stored reconstruction again; --force runs the method on every scene again.

A dataset whose split lists scenes that are not complete (an interrupted `panoscan generate`) is refused
with the number missing; finish it by rerunning generate, or pass --complete-only to bench the complete
scenes (the others are listed as missing from the dataset, not as failures of the method, and the
leaderboard flags the run as partial).

Exit status: 0 when the run completed, even if some scenes failed: a benchmark run's product is its
result files, and failures and time-outs are recorded there and listed at the end on stderr (also with
--quiet and --json), with the first error of each failing metric. With --strict, any failed scene or
failed metric (a metric error on some scene, e.g. weights not installed) makes the exit status 3; an
undefined value (NaN with its reason) is a result and does not. Bad arguments (unknown method, metric or scene, a folder that is not a dataset, an empty
split, an incomplete dataset without --complete-only, --workers or --threads below 1) exit with 1.

Examples:
  panoscan bench --method accumulate --data demo-output/dataset
  panoscan bench --method gray --data DIR --split val --scenes scene_000001 scene_000002 --workers 2 --timeout 600
  panoscan bench --method accumulate --data DIR --method-arg percentile=98 --label accumulate-p98
"""

from __future__ import annotations

import argparse
import math
import sys

from panoscan.cli._out import emit, table

NAME = "bench"
HELP = "run a method over a dataset split, score it, write results"

EXIT_FAILURES = 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan bench``: one per field of :class:`benchmark.config.BenchConfig`, and --strict."""
    from benchmark.config import add_cli_arguments

    add_cli_arguments(p)
    p.add_argument("--strict", action="store_true", help=f"exit {EXIT_FAILURES} when any scene or metric failed")


def _fmt(v: float | str | None) -> str:
    if v in ("inf", "-inf"):  # a perfect reconstruction's PSNR (results store inf as a string)
        return str(v)
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4g}" if abs(v) < 1000 else f"{v:.0f}"


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""
    from benchmark.config import from_cli
    from benchmark.harness import run as run_bench
    from panoscan.errors import PanoScanError

    if args.rescore and args.force:
        raise PanoScanError("--rescore and --force exclude each other (--force reruns and scores everything)")
    result = run_bench(from_cli(args), progress=not (args.quiet or args.json))
    s = result.summary
    c = s["counts"]
    rows, not_applicable = [], []
    for name, agg in s["aggregate"].items():
        spec = s["metric_specs"][name]
        if agg["n"] == 0 and agg["n_failed"] == 0 and not agg.get("n_undefined"):
            not_applicable.append(name)
            continue
        arrow = "higher" if spec["higher_is_better"] else "lower"
        rows.append([name, _fmt(agg["mean"]), _fmt(agg["std"]), str(agg["n"]), str(agg["n_failed"]),
                     str(agg.get("n_undefined", 0)), f"{arrow} is better", spec["kind"]])
    tim = s["timing"]
    text = [f"{s['label']} on {s['dataset']}/{s['split']} (alignment {s['alignment']}): {c['ok']}/{c['total']} "
            f"scenes ok, {c['error']} failed, {c['timeout']} timed out, {c['skipped']} skipped (already scored), "
            f"{c.get('rescored', 0)} scored again from stored reconstructions"]
    if s.get("replaced"):
        text.append(f"run afresh: {len(s['replaced'])} scenes whose stored results were made from another "
                    "scene file (a regenerated or different dataset of this name, or results of an older panoscan)")
    if s.get("not_run") or s.get("stale") or s.get("dataset_missing"):
        text.append(f"not in this summary: {len(s.get('not_run', []))} scenes of the split never run, "
                    f"{len(s.get('stale', []))} with results of another configuration or scene file, "
                    f"{len(s.get('dataset_missing', []))} missing from the dataset (not complete)")
    for sid, why in sorted((s.get("dataset_corrupt") or {}).items()):
        text.append(f"DATASET ERROR {sid} (not run, not counted against the method): {why}")
    if rows:
        text += ["", table(rows, ["metric", "mean", "std", "n", "n failed", "n undefined", "direction", "kind"])]
    text += ["", f"end-to-end {_fmt(tim['end_to_end_s']['mean'])} s/scene (mean), peak memory "
                 f"{_fmt(tim['peak_memory_mb']['max'])} MiB (max)"]
    if not_applicable and c["ok"]:  # with no scene reconstructed, no metric was tried
        text += ["", "not applicable to the reconstructed scenes: " + ", ".join(not_applicable)]
    elif not c["ok"]:
        text += ["", "no scene was reconstructed: no metric computed"]
    mu = s.get("metric_undefined") or {}
    if mu:
        text += ["", "undefined (NaN with its reason: a result, not averaged in, not scored again):"]
        text += [f"  {name}: on {e['n']} scene(s), first on {e['scene_id']}: {e['message']}" for name, e in mu.items()]
    text += ["", f"results: {result.method_dir}  (summary: {result.summary_path})"]
    emit(args, {"summary_path": str(result.summary_path), **s}, "\n".join(text))
    problems = _problems(s)
    if problems:  # always, also with --quiet / --json: failures must not go unseen
        print("\n".join(problems), file=sys.stderr)
    return EXIT_FAILURES if (args.strict and (s["failures"] or s.get("metric_failures"))) else 0


def _problems(s: dict) -> list[str]:
    """The lines for stderr: failed scenes, failing metrics (first error each), unavailable metrics."""
    out = []
    if s["failures"]:
        out.append(f"FAILED SCENES ({len(s['failures'])}):")
        out += [f"  {f['scene_id']}: {f['status']}: {f['type']}: {f['message']}" for f in s["failures"]]
    mf = s.get("metric_failures") or {}
    if mf:
        out.append(f"FAILED METRICS ({len(mf)}; the scenes are scored again on the next run):")
        out += [f"  {name}: failed on {e['n']} scene(s), first on {e['scene_id']}: {e['message']}"
                for name, e in mf.items()]
    if s.get("metrics_unavailable"):
        out.append("metrics not available: " + "; ".join(f"{k} ({v})" for k, v in s["metrics_unavailable"].items()))
    return out
