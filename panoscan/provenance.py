"""Provenance stamped on every artifact: versions, git hash, machine, date."""

from __future__ import annotations

import datetime as _dt
import functools
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from panoscan._version import __version__

__all__ = ["git_hash", "short_hash", "versions", "provenance", "utc_now"]

_PKGS = ("numpy", "h5py", "opencv-python-headless", "scikit-image", "colour-science", "numba", "mitsuba",
         "torch", "dask")


@functools.lru_cache(maxsize=1)
def git_hash() -> str:
    """The git commit of the source tree this package runs from (``+dirty`` when modified), or ``unknown``."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def short_hash(full: object, n: int = 12) -> str:
    """A git hash as printed in tables: its first ``n`` hex digits, keeping a ``+dirty`` mark.

    A modified source tree must stay visible wherever a result's provenance is shown.
    """
    text = str(full or "?")
    head, plus, tail = text.partition("+")
    return head[:n] + (plus + tail if plus else "")


@functools.lru_cache(maxsize=1)
def versions() -> dict[str, str]:
    """Versions of panoscan and of the libraries that shape its output (only those installed)."""
    out = {"panoscan": __version__, "python": platform.python_version()}
    for name in _PKGS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def utc_now() -> str:
    """The current time, ISO 8601 in UTC, to the second.

    When ``SOURCE_DATE_EPOCH`` is set (the reproducible-builds convention), that time is used instead, so
    artifacts made from the same inputs are byte-identical across runs.
    """
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch:
        try:
            return _dt.datetime.fromtimestamp(int(epoch), _dt.timezone.utc).isoformat()
        except ValueError:
            pass
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def provenance(*, machine: bool = True) -> dict[str, Any]:
    """The block every manifest, scene file and result carries.

    ``machine=False`` leaves out the machine (a scene file is the same whichever node of a cluster made it).
    """
    out: dict[str, Any] = {"panoscan_version": __version__, "git_hash": git_hash(), "versions": versions()}
    if machine:
        out["machine"] = {"node": platform.node(), "platform": platform.platform(), "processor": platform.machine()}
    out["created"] = utc_now()
    return out
