"""The ``panoscan`` command line.

Each subcommand is a module in :mod:`panoscan.cli` with ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import nothing heavy at module level
(no torch, mitsuba or cv2): the work is imported inside ``run``. A command appears here when it works.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence

from panoscan._version import __version__
from panoscan.errors import PanoScanError

__all__ = ["main", "build_parser", "COMMANDS"]

#: Subcommand modules, in the order ``--help`` shows them.
COMMANDS: tuple[str, ...] = (
    "generate",
    "simulate",
    "capture",
    "train",
    "bench",
    "leaderboard",
    "inspect",
    "ls",
    "validate",
    "info",
    "weights",
)


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="print nothing but errors (and --json data)")
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                        help="print machine-readable JSON on stdout")
    return common


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (imports every command module, none of their heavy dependencies)."""
    common = _common()
    parser = argparse.ArgumentParser(
        prog="panoscan", parents=[common],
        description="PanoScan: make event-camera panorama datasets from rotational scans and benchmark "
                    "reconstruction methods on them.",
    )
    parser.add_argument("--version", action="version", version=f"panoscan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"panoscan.cli.{name}")
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.__doc__, parents=[common],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 1 a user-facing error, 2 bad usage, 130 interrupted)."""
    parser = build_parser()
    argv = list(argv) if argv is not None else sys.argv[1:]
    args = parser.parse_args(argv)
    args.argv = argv
    args.quiet = getattr(args, "quiet", False)
    args.json = getattr(args, "json", False)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except PanoScanError as exc:
        if args.json:
            print(json.dumps({"error": str(exc)}))
        print(f"panoscan {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"panoscan {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `panoscan ... | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
