"""Turn benchmark results into leaderboard tables: Markdown, CSV (per scene), LaTeX or one HTML page.

RESULTS may be a results root (every RESULTS/<dataset>/<split>/<label>/summary.json below it), a dataset,
split or run folder, or summary files. Runs are grouped by (dataset, split, alignment): each group gets its
own tables, never mixed. Tables: one per metric kind recorded (full-reference as in the paper's Table 1,
reference-free, trajectory), best of each column marked by the metric's direction, methods that use
ground-truth poses marked with a dagger, failures and time-outs counted; and a timing table (Table 3).
Every table carries a provenance line (dataset, split, alignment, panoscan version, git hash, run dates).
The HTML page is self-contained (sortable tables, a qualitative grid with zoomed crops).

Examples:
  panoscan leaderboard results
  panoscan leaderboard results/demo/test --format latex --out table.tex
  panoscan leaderboard results --format html --out leaderboard.html --data demo-output/dataset \
      --scenes scene_000000 scene_000003

Counts are against the split's scene count ("2/5"); a run that does not cover the whole split (a --scenes
run, or bench --complete-only on an incomplete dataset) is flagged with a double dagger and never marked
best. --data must be the dataset the results were made on (checked against the scene checksums they
record); an unknown --scenes id is an error. Without --out the tables are printed on stdout, also with
--quiet (which silences only the "wrote ..." line), so ``panoscan leaderboard RESULTS -q > table.md`` works.
When no run has a full-reference value (a dataset without ground truth) and reference-free values exist,
the empty full-reference table is left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from panoscan.cli._out import emit

NAME = "leaderboard"
HELP = "tables (md, csv, latex) or an HTML page from benchmark results"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan leaderboard``."""
    p.add_argument("results", nargs="+", metavar="RESULTS", help="results folders or summary.json files")
    p.add_argument("--format", default="md", choices=("md", "csv", "latex", "html"),
                   help="output format (default md; csv = the per-scene table)")
    p.add_argument("--out", default=None, metavar="PATH", help="write here instead of stdout")
    p.add_argument("--scenes", nargs="+", default=None, metavar="ID",
                   help="scenes of the HTML grid (ids such as scene_000003)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="the dataset folder the results were made on (ground-truth images of the HTML grid)")


def run(args: argparse.Namespace) -> int:
    """Render the leaderboard."""
    from leaderboard.render import render
    from leaderboard.results import load_runs

    runs = load_runs(args.results)
    opts = {"scenes": args.scenes, "data_dir": args.data} if args.format == "html" else {}
    text = render(runs, args.format, **opts)
    info = {"runs": [{"dataset": r.dataset, "label": r.label, "dir": str(r.dir)} for r in runs],
            "format": args.format}
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        info["out"] = str(out)
        emit(args, info, f"wrote {out} ({len(runs)} runs, {args.format})")
    elif args.json:
        emit(args, {**info, "text": text})
    else:  # the table is the command's product: printed even with --quiet (which silences only chatter)
        print(text.rstrip("\n"))
    return 0
