"""What every metric declares, so the harness and leaderboard never branch on a metric's name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["Metric", "MetricKind"]

MetricKind = Literal["full_reference", "reference_free", "trajectory"]


@dataclass(frozen=True)
class Metric:
    """A registered metric (registry group ``panoscan.metrics`` points at instances of this).

    Attributes:
        name: registry name, also the column name in results.
        fn: the functional form. ``full_reference``: ``fn(pred, gt, mask=None, **kw) -> float``;
            ``reference_free``: ``fn(pred, context, mask=None, **kw) -> float`` where ``context`` is the
            scene's cached event-side data; ``trajectory``: ``fn(t_us, q_est, t_ref_us, q_ref, **kw) -> float``.
        higher_is_better: the direction used to mark the best method.
        range: (low, high) of possible values (``float('inf')`` allowed).
        kind: which inputs it needs.
        requires: extras it needs (e.g. ``("torch",)``).
        unit: printed after values ("dB", "deg", "").
        version: bumped whenever the metric's values change (a fix, a new mask rule): stored results
            scored with another version are scored again (from their stored reconstructions) on a rerun.
    """

    name: str
    fn: Callable[..., float]
    higher_is_better: bool
    range: tuple[float, float]
    kind: MetricKind
    requires: tuple[str, ...] = ()
    unit: str = ""
    version: str = "1"

    @property
    def __doc__(self) -> str | None:  # type: ignore[override]
        """The docstring of the functional form (``panoscan ls metrics`` shows its first line)."""
        return getattr(self.fn, "__doc__", None)

    def __call__(self, *args: Any, **kwargs: Any) -> float:
        """Call the functional form."""
        return self.fn(*args, **kwargs)
