"""The event batch of docs/FORMAT.md: a numpy structured array with fields x, y, t, p.

x, y: uint16 pixel coordinates; t: int64 microseconds; p: int8 in {-1, +1}; sorted by t.
"""

from __future__ import annotations

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["EVENT_DTYPE", "empty_events", "make_events", "concat_events", "check_events"]

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])


def empty_events(n: int = 0) -> np.ndarray:
    """A zero-filled event array of length ``n``."""
    return np.zeros(int(n), dtype=EVENT_DTYPE)


def make_events(x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray, *, sort: bool = False) -> np.ndarray:
    """Pack four equal-length arrays into an event array (copies; optionally stable-sorts by t).

    Raises:
        PanoScanError: lengths differ or a polarity is not -1/+1.
    """
    x, y, t, p = (np.asarray(a) for a in (x, y, t, p))
    n = x.shape[0]
    if not (y.shape[0] == t.shape[0] == p.shape[0] == n):
        raise PanoScanError(f"event fields differ in length: x {n}, y {y.shape[0]}, t {t.shape[0]}, p {p.shape[0]}")
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"] = x, y, t
    pp = p.astype(np.int8)
    if n and not np.all((pp == 1) | (pp == -1)):
        bad = np.unique(pp[(pp != 1) & (pp != -1)])[:5]
        raise PanoScanError(f"event polarity must be -1 or +1, got {bad.tolist()}")
    ev["p"] = pp
    if sort and n:
        ev = ev[np.argsort(ev["t"], kind="stable")]
    return ev


def concat_events(batches: list[np.ndarray]) -> np.ndarray:
    """Concatenate event batches (kept in the given order)."""
    batches = [b for b in batches if len(b)]
    return np.concatenate(batches).astype(EVENT_DTYPE, copy=False) if batches else empty_events()


def check_events(ev: np.ndarray, width: int | None = None, height: int | None = None) -> None:
    """Raise :class:`PanoScanError` if ``ev`` breaks the conventions (dtype, sortedness, bounds, polarity)."""
    if ev.dtype != EVENT_DTYPE:
        raise PanoScanError(f"events must have dtype {EVENT_DTYPE}, got {ev.dtype}")
    if len(ev) == 0:
        return
    if np.any(np.diff(ev["t"]) < 0):
        raise PanoScanError("events are not sorted by t")
    if not np.all((ev["p"] == 1) | (ev["p"] == -1)):
        raise PanoScanError("event polarity must be -1 or +1")
    if width is not None and int(ev["x"].max()) >= width:
        raise PanoScanError(f"event x {int(ev['x'].max())} outside the sensor width {width}")
    if height is not None and int(ev["y"].max()) >= height:
        raise PanoScanError(f"event y {int(ev['y'].max())} outside the sensor height {height}")
