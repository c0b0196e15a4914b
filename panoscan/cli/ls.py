"""List registered plugins: methods, renderers, scene sources, metrics.

Listing imports each plugin module to read its declared attributes (``requires``, ``uses_gt_poses``,
a one-line description); a plugin whose module fails to import, or an entry point whose name clashes with
a built-in or another entry point, is listed with the error (the others stay usable).
"""

from __future__ import annotations

import argparse
import math

from panoscan import registry
from panoscan.cli._out import emit, table

NAME = "ls"
HELP = "list methods, renderers, scene sources or metrics"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan ls``."""
    p.add_argument("group", choices=registry.GROUPS, help="which registry to list")


def _describe(group: str, name: str) -> dict:
    info: dict = {"name": name, "target": registry.target(group, name)}
    try:
        obj = registry.get(group, name)
    except Exception as exc:  # listing must show broken plugins, not crash on them
        info["error"] = f"{type(exc).__name__}: {exc}"
        return info
    doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
    info["summary"] = doc[0] if doc else ""
    info["requires"] = list(getattr(obj, "requires", ()) or ())
    if group == "methods":
        info["uses_gt_poses"] = bool(getattr(obj, "uses_gt_poses", False))
        info["cost"] = str(getattr(obj, "cost", "fast"))
    if group == "metrics":
        for key in ("higher_is_better", "range", "kind", "unit"):
            if hasattr(obj, key):
                val = getattr(obj, key)
                info[key] = [_finite_or_none(v) for v in val] if isinstance(val, tuple) else val
    info["summary"] = info["summary"].replace("``", "`")
    return info


def _finite_or_none(v: object) -> object:
    """JSON has no Infinity: an unbounded end of a range is null."""
    return v if not isinstance(v, float) or math.isfinite(v) else None


def _range_text(r: list | None) -> str:
    if not r:
        return "-"
    lo, hi = (("-inf" if i == 0 else "inf") if v is None else f"{v:g}" for i, v in enumerate(r))
    return f"[{lo}, {hi}]"


def run(args: argparse.Namespace) -> int:
    """List one registry group."""
    items = [_describe(args.group, n) for n in registry.names(args.group)]
    items += [{"name": n, "target": None, "error": f"DuplicateNameError: {why}"}
              for n, why in registry.problems(args.group).items()]
    header = ["name", "requires"] + (["gt poses"] if args.group == "methods" else [])
    if args.group == "metrics":
        header += ["kind", "better", "range"]
    header.append("summary")
    rows = []
    for it in items:
        row = [it["name"], ",".join(it.get("requires", [])) or "-"]
        if args.group == "methods":
            row.append("yes" if it.get("uses_gt_poses") else "no")
        if args.group == "metrics":
            better = it.get("higher_is_better")
            row += [it.get("kind", "-"), "-" if better is None else ("higher" if better else "lower"),
                    _range_text(it.get("range"))]
        row.append(it.get("error") or it.get("summary", ""))
        rows.append(row)
    emit(args, items, table(rows, header) if rows else f"no {args.group} registered")
    return 0
