"""Small output helpers shared by the commands: text for people, JSON for scripts."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

__all__ = ["emit", "say", "table"]


def say(args: argparse.Namespace, text: str = "") -> None:
    """Print a line for people unless ``--quiet`` or ``--json`` (then it goes nowhere / to stderr)."""
    if args.quiet:
        return
    print(text, file=sys.stderr if args.json else sys.stdout)


def emit(args: argparse.Namespace, data: Any, text: str | None = None) -> None:
    """Print ``data`` as JSON with ``--json``, else ``text`` (unless ``--quiet``)."""
    if args.json:
        print(json.dumps(data, indent=2, default=str))
    elif not args.quiet and text is not None:
        print(text)


def table(rows: list[list[str]], header: list[str]) -> str:
    """A plain aligned text table."""
    cols = [header, *rows]
    widths = [max(len(str(r[i])) for r in cols) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(header, widths)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)
