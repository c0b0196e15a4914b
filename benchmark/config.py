"""The typed configuration of a benchmark run (docs/BENCHMARK.md): every default defined once, here.

:class:`BenchConfig` is what :func:`benchmark.harness.run_benchmark` runs and what ``panoscan bench`` builds
its options from (:func:`add_cli_arguments`, :func:`from_cli`), so the two never disagree on a default.
This module imports nothing heavy: the CLI's parser reads it.
"""

from __future__ import annotations

import argparse
import dataclasses
import numbers
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmark.gauge import DEFAULT_GAUGE, GAUGES
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["ALIGNMENTS", "BenchConfig", "add_cli_arguments", "from_cli"]

#: Alignments before full-reference metrics: ``none`` is the paper's protocol.
ALIGNMENTS: tuple[str, ...] = ("none", "affine", "histogram")
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+@-]*$")


def _cli(flag: str, help: str, **kw: Any) -> dict[str, Any]:
    return {"cli": {"flag": flag, "help": help, **kw}}


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run: which method on which scenes, how it runs and how it is scored.

    Attributes:
        method: a name in the ``methods`` registry.
        data: the dataset folder.
        split: which ``splits/<split>.txt``.
        scene_ids: a subset of the split (in this order); None = the whole split.
        method_args: configuration overrides: a dict, ``key=value`` strings, or a Config instance.
        workers: how many scenes run at a time (one child process each), >= 1.
        timeout_s: wall-clock limit per scene for the method (its setup and reconstruction), > 0; None = none.
        out: the results root.
        metrics: metric names; None = every registered metric that can be loaded.
        alignment: one of :data:`ALIGNMENTS`, before full-reference metrics.
        gauge: ``trajectory`` (a method's own trajectory's world frame is aligned onto the ground truth's
            before scoring, :mod:`benchmark.gauge`) or ``none`` (scored in the frame it returned).
        label: the results folder and leaderboard row name; None = :attr:`run_label`'s default.
        threads: when set (>= 1), OMP/MKL/OpenBLAS/Numba thread counts of each child.
        scene_images: store the ground truth and event image of each scene for the leaderboard's grid.
        rescore: score again every chosen scene with a stored reconstruction of this method key.
        force: run the method on every chosen scene again, whatever is stored.
        complete_only: on an incomplete dataset, run its complete scenes instead of refusing.
    """

    method: str = field(metadata=_cli("--method", "a registered method (see `panoscan ls methods`)",
                                      required=True))
    data: str | Path = field(metadata=_cli("--data", "the dataset folder", required=True, metavar="DIR"))
    split: str = field(default="test", metadata=_cli("--split", "which split (default: {default})"))
    scene_ids: tuple[str, ...] | None = field(default=None, metadata=_cli(
        "--scenes", "only these scenes of the split", nargs="+", metavar="ID"))
    method_args: Any = field(default=None, metadata=_cli(
        "--method-arg", "override a field of the method's Config (repeatable)", action="append",
        metavar="KEY=VALUE"))
    workers: int = field(default=1, metadata=_cli("--workers", "scenes run at a time (default {default})",
                                                  type=int, metavar="K"))
    timeout_s: float | None = field(default=None, metadata=_cli(
        "--timeout", "seconds per scene for the method before it is killed (default: none)", type=float,
        metavar="S"))
    out: str | Path = field(default="results", metadata=_cli("--out", "results root (default: {default})",
                                                             metavar="RESULTS"))
    metrics: tuple[str, ...] | None = field(default=None, metadata=_cli(
        "--metrics", "metrics to compute (default: every registered one that applies); naming a "
                     "reference-free metric computes it on synthetic scenes too", nargs="+", metavar="NAME"))
    alignment: str = field(default="none", metadata=_cli(
        "--alignment", "alignment before full-reference metrics (default {default}, the paper's protocol)",
        choices=ALIGNMENTS))
    gauge: str = field(default=DEFAULT_GAUGE, metadata=_cli(
        "--gauge", "world frame of a method that returns its own trajectory: 'trajectory' re-samples its "
                   "panorama into the ground truth's frame before scoring (default {default}), 'none' scores "
                   "it as returned", choices=GAUGES))
    label: str | None = field(default=None, metadata=_cli(
        "--label", "results folder / leaderboard row name (default: method, with @ALIGNMENT unless none, "
                   "@gauge-none with --gauge none)"))
    threads: int | None = field(default=None, metadata=_cli(
        "--threads", "thread count (OMP/MKL/Numba), >= 1, of each scene's process (default: the libraries')",
        type=int, metavar="N"))
    scene_images: bool = True
    rescore: bool = field(default=False, metadata=_cli(
        "--rescore", "score every stored reconstruction again without running the method", action="store_true"))
    force: bool = field(default=False, metadata=_cli("--force", "run the method on every scene again",
                                                     action="store_true"))
    complete_only: bool = field(default=False, metadata=_cli(
        "--complete-only", "on an incomplete dataset (interrupted generate), bench only its complete scenes "
                           "instead of refusing", action="store_true"))

    def __post_init__(self) -> None:
        if self.alignment not in ALIGNMENTS:
            raise unknown_name("alignment", self.alignment, ALIGNMENTS)
        if self.gauge not in GAUGES:
            raise unknown_name("gauge", self.gauge, GAUGES)
        if int(self.workers) < 1:
            raise PanoScanError(f"workers must be >= 1, got {self.workers}")
        object.__setattr__(self, "workers", int(self.workers))
        threads = self.threads
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or int(threads) < 1):
            raise PanoScanError(f"threads must be a whole number >= 1 (or unset, for the libraries' defaults), "
                                f"got {threads!r}")
        object.__setattr__(self, "threads", None if threads is None else int(threads))
        if self.timeout_s is not None and not float(self.timeout_s) > 0:
            raise PanoScanError(f"timeout must be > 0 seconds, got {self.timeout_s}")
        label = self.run_label
        if not _SAFE.match(label) or label.startswith("_"):
            raise PanoScanError(f"label {label!r} must be a plain file name (letters, digits, . _ + @ -)")
        if not _SAFE.match(str(self.split)):
            raise PanoScanError(f"split {self.split!r} must be a plain name (letters, digits, . _ + @ -), e.g. test")

    @property
    def run_label(self) -> str:
        """The label: given, else the method name (+ ``@<alignment>``, + ``@gauge-none`` when not the defaults).

        An unaligned run (``gauge="none"``) thus never overwrites an aligned one.
        """
        if self.label:
            return self.label
        label = self.method if self.alignment == "none" else f"{self.method}@{self.alignment}"
        return label if self.gauge == DEFAULT_GAUGE else f"{label}@gauge-{self.gauge}"


def add_cli_arguments(p: argparse.ArgumentParser) -> None:
    """Add one option per :class:`BenchConfig` field that has a command-line form, with its default."""
    for f in dataclasses.fields(BenchConfig):
        spec = dict(f.metadata.get("cli") or {})
        if not spec:
            continue
        flag = spec.pop("flag")
        default = None if f.default is dataclasses.MISSING else f.default
        if spec.get("action") == "append":
            default = []
        spec["help"] = spec["help"].format(default=default)
        if not spec.get("required"):
            spec["default"] = default
        p.add_argument(flag, dest=f.name, **spec)


def from_cli(args: argparse.Namespace) -> BenchConfig:
    """The :class:`BenchConfig` of parsed ``panoscan bench`` options (``--method-arg`` parsed as overrides)."""
    from panoscan.config import parse_overrides

    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(BenchConfig) if hasattr(args, f.name)}
    values["method_args"] = parse_overrides(values.get("method_args") or [])
    for name in ("scene_ids", "metrics"):
        if values.get(name) is not None:
            values[name] = tuple(values[name])
    return BenchConfig(**values)
