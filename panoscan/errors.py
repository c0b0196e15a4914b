"""Exceptions shared by every part of PanoScan.

The CLI turns a :class:`PanoScanError` into one line on stderr and exit code 1; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["PanoScanError", "UnknownNameError", "DuplicateNameError", "MissingDependencyError",
           "FormatError"]


class PanoScanError(Exception):
    """Base class of the errors a user can cause and fix (bad input, missing file, unknown name)."""


class UnknownNameError(PanoScanError, KeyError):
    """A name that is not in a registry or preset table; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DuplicateNameError(PanoScanError):
    """Two plugins claim the same name in one registry group."""


class MissingDependencyError(PanoScanError, ImportError):
    """An optional dependency or weight file is missing; the message says what to install or where."""


class FormatError(PanoScanError):
    """A file that is not a valid PanoScan artifact (truncated, foreign, wrong schema)."""


def did_you_mean(name: str, known: list[str] | tuple[str, ...]) -> str:
    """``"; did you mean 'x'?"`` for the closest known name, or ``""`` when none is close."""
    import difflib

    close = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def unknown_name(kind: str, name: str, known: list[str] | tuple[str, ...]) -> UnknownNameError:
    """Build an :class:`UnknownNameError` with the known names and a did-you-mean suggestion."""
    known = sorted(known)
    hint = did_you_mean(name, known)
    return UnknownNameError(f"unknown {kind} {name!r}{hint} (known: {', '.join(known) or 'none'})")
