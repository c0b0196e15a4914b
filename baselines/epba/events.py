"""Event selection for EPBA / EMBA: the event budget, mini-batches and pairs of consecutive events.

The budget keeps *whole sensor pixels*: a seeded random subset of pixels is chosen so that their events
total at most ``budget``; every event of a chosen pixel is kept, so "the previous event at this pixel" is
the true previous event and every pair of the solvers stays exact. Events are then grouped in consecutive
mini-batches of ``batch`` events sharing one rotation (at the batch's mid time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["EventSet", "select_pixels", "load_events", "pair_previous", "batch_times"]


@dataclass(frozen=True)
class EventSet:
    """The events the solvers use (read-only arrays, sorted by time).

    Attributes:
        pix: [N] int32 flat sensor pixel ``y * width + x``.
        t: [N] int64 microseconds.
        s: [N] float64 polarity (+1 / -1).
        prev: [N] int64 index of the previous event at the same pixel (-1 for a pixel's first event).
        batch: events per rotation.
        n_total: events in the scene (before the budget).
        n_pixels: sensor pixels kept.
        fraction_pixels: share of the sensor's pixels kept.
    """

    pix: np.ndarray
    t: np.ndarray
    s: np.ndarray
    prev: np.ndarray
    batch: int
    n_total: int
    n_pixels: int
    fraction_pixels: float

    @property
    def n(self) -> int:
        """Number of events kept."""
        return int(self.t.shape[0])

    @property
    def n_batches(self) -> int:
        """Number of mini-batches."""
        return -(-self.n // self.batch)

    def summary(self) -> dict[str, Any]:
        """JSON-able counts."""
        return {"events_total": int(self.n_total), "events_used": self.n, "pixels_used": int(self.n_pixels),
                "fraction_pixels": float(self.fraction_pixels), "pairs": int((self.prev >= 0).sum()),
                "batches": self.n_batches}


def select_pixels(counts: np.ndarray, budget: int, seed: int = 0) -> np.ndarray:
    """Boolean mask of sensor pixels whose events total at most ``budget`` (all of them if they fit).

    Pixels are taken in a seeded random order (spatially uniform on average) while the running total stays
    within the budget; a pixel that would overflow it is skipped.

    Args:
        counts: [P] events per pixel.
        budget: the most events to keep (<= 0: no limit).
        seed: the order's seed.
    """
    counts = np.asarray(counts, dtype=np.int64)
    keep = counts > 0
    if budget <= 0 or counts.sum() <= budget:
        return keep
    order = np.random.default_rng(seed).permutation(counts.shape[0])
    cum = np.cumsum(counts[order])
    chosen = order[cum <= budget]
    out = np.zeros(counts.shape[0], dtype=bool)
    out[chosen] = True
    return out & keep


@nb.njit(cache=True)
def _pair_previous(pix: np.ndarray, n_pixels: int) -> np.ndarray:
    last = np.full(n_pixels, -1, dtype=np.int64)
    prev = np.empty(pix.shape[0], dtype=np.int64)
    for k in range(pix.shape[0]):
        prev[k] = last[pix[k]]
        last[pix[k]] = k
    return prev


def pair_previous(pix: np.ndarray, n_pixels: int) -> np.ndarray:
    """Index of the previous event at the same pixel for every event (-1 for the first), time order."""
    return _pair_previous(np.ascontiguousarray(pix, dtype=np.int32), int(n_pixels))


def batch_times(t: np.ndarray, batch: int) -> np.ndarray:
    """Mid time ``(t_first + t_last) / 2`` (float us) of every mini-batch of ``batch`` consecutive events."""
    n = t.shape[0]
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    return 0.5 * (t[starts].astype(np.float64) + t[ends].astype(np.float64))


def load_events(source: Any, width: int, height: int, *, budget: int = 0, batch: int = 100, seed: int = 0,
                t_range_us: tuple[int, int] | None = None, chunk: int = 2_000_000) -> EventSet:
    """Read a scene's events under the budget (two passes over the file: counts, then the kept pixels).

    Args:
        source: a :class:`benchmark.api.Scene` (anything with ``iter_events``) or an event array.
        width: sensor width.
        height: sensor height.
        budget: the most events to keep (whole pixels; <= 0: every event).
        batch: events per mini-batch.
        seed: the pixel order's seed.
        t_range_us: only events with ``t0 <= t < t1`` (None: all).
        chunk: events read per step.
    """
    if batch < 1:
        raise PanoScanError(f"batch must be >= 1, got {batch}")

    def chunks():
        if isinstance(source, np.ndarray):
            for s in range(0, len(source), chunk):
                yield source[s:s + chunk]
        else:
            yield from source.iter_events(chunk)

    def in_range(ev: np.ndarray) -> np.ndarray:
        if t_range_us is None:
            return ev
        return ev[(ev["t"] >= t_range_us[0]) & (ev["t"] < t_range_us[1])]

    n_pix = int(width) * int(height)
    counts = np.zeros(n_pix, dtype=np.int64)
    n_total = 0
    for ev in chunks():
        n_total += len(ev)
        ev = in_range(ev)
        counts += np.bincount(ev["y"].astype(np.int64) * width + ev["x"], minlength=n_pix)[:n_pix]
    keep = select_pixels(counts, budget, seed)
    parts_pix, parts_t, parts_s = [], [], []
    for ev in chunks():
        ev = in_range(ev)
        pix = ev["y"].astype(np.int32) * np.int32(width) + ev["x"].astype(np.int32)
        sel = keep[pix]
        parts_pix.append(pix[sel])
        parts_t.append(ev["t"][sel].astype(np.int64))
        parts_s.append(ev["p"][sel].astype(np.float64))
    pix = np.concatenate(parts_pix) if parts_pix else np.zeros(0, np.int32)
    t = np.concatenate(parts_t) if parts_t else np.zeros(0, np.int64)
    s = np.concatenate(parts_s) if parts_s else np.zeros(0)
    if len(t) < 2:
        raise PanoScanError(f"only {len(t)} events left after the budget ({budget}) and the time range")
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        pix, t, s = pix[order], t[order], s[order]
    s = np.where(s > 0, 1.0, -1.0)
    prev = pair_previous(pix, n_pix)
    out = EventSet(pix=pix, t=t, s=s, prev=prev, batch=int(batch), n_total=int(n_total),
                   n_pixels=int(keep.sum()), fraction_pixels=float(keep.sum() / max(int((counts > 0).sum()), 1)))
    for a in (out.pix, out.t, out.s, out.prev):
        a.setflags(write=False)
    return out
