"""What every metric declares, so the harness and leaderboard never branch on a metric's name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from panoscan.plugins import EmptyConfig, make_config

__all__ = ["Metric", "MetricKind"]

MetricKind = Literal["full_reference", "reference_free", "trajectory"]


@dataclass(frozen=True)
class Metric:
    """A registered metric (registry group ``panoscan.metrics`` points at instances of this).

    The plugin protocol (docs/PLUGINS.md) on an instance: ``name``, ``requires``, ``version`` are fields,
    ``Config`` is :class:`panoscan.plugins.EmptyConfig` (a metric's parameters are fixed by its ``version``)
    and :meth:`from_config` returns the metric itself.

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
    Config: ClassVar[type] = EmptyConfig

    def from_config(self, config: Any = None, /, **overrides: Any) -> Metric:
        """The metric itself: it takes no configuration (any field given is refused, naming the metric).

        Raises:
            PanoScanError: a configuration field was given.
        """
        make_config(EmptyConfig, config, **overrides)
        return self

    @property
    def __doc__(self) -> str | None:  # type: ignore[override]
        """The docstring of the functional form (``panoscan ls metrics`` shows its first line)."""
        return getattr(self.fn, "__doc__", None)

    def __call__(self, *args: Any, **kwargs: Any) -> float:
        """Call the functional form."""
        return self.fn(*args, **kwargs)
