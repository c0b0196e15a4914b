"""Check scene files (schema v1) and datasets; print each problem as ``path: field: message``.

Each PATH is a scene file (``.h5``) or a dataset folder (``manifest.json``, ``scenes/``, ``splits/``):
for a folder, every scene the manifest lists as complete is validated and its SHA-256 compared with the
manifest's; scene files the manifest does not list and split entries it does not know are reported too.
Exit code 1 when anything is wrong. ``--json`` prints the problems as a list of {path, field, message}.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from panoscan.cli._out import emit, say

NAME = "validate"
HELP = "check scene files and datasets against the scene-file schema"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan validate``."""
    p.add_argument("paths", nargs="+", metavar="PATH", help="scene files (.h5) or dataset folders")
    p.add_argument("--no-checksum", action="store_true", help="skip comparing files with manifest checksums")


def run(args: argparse.Namespace) -> int:
    """Validate every path; exit 1 when any problem is found."""
    from panoscan.dataset import validate_dataset
    from panoscan.format import Problem, validate

    problems: list[Any] = []
    n = 0
    for raw in args.paths:
        path = Path(raw)
        if path.is_dir():
            found, k = validate_dataset(path, not args.no_checksum)
            n += k
        elif not path.exists():
            found = [Problem(str(path), "file", "no such file or folder")]
        else:
            found = validate(path)
            n += 1
        problems += found
        if not args.json:
            for p in found:
                print(str(p))
    if args.json:
        emit(args, [p.to_dict() for p in problems])
    say(args, f"{n} scene file(s) checked: " + (f"{len(problems)} problem(s)" if problems else "all valid"))
    return 1 if problems else 0
