"""The opened event file every decoder of :mod:`panoscan.pipeline.event_formats` returns.

Its own module so that the per-family decoders (:mod:`panoscan.pipeline._event_decoders_binary`,
:mod:`panoscan.pipeline._event_decoders_arrays`) and the public front end can all import it without a cycle.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["DEFAULT_CHUNK", "EventFile", "one_line"]

#: Events a chunk holds unless the caller says otherwise.
DEFAULT_CHUNK = 1 << 20


def one_line(exc: BaseException) -> str:
    """``exc``'s message on one line (errors of this package are one line), or its type name if it has none."""
    return " ".join(str(exc).split()) or type(exc).__name__


@dataclass
class EventFile:
    """An opened event file: what it holds (known before any event is read) and its chunk iterator.

    Attributes:
        path: the file.
        format: one of :data:`panoscan.pipeline.event_formats.EVENT_FORMATS`.
        layout: where/how the events are stored (e.g. ``"EVT 3.0 words after a 312-byte header"``).
        size: the sensor (width, height) the file states, or None.
        t_unit: the unit the file's times are in (``"us"`` or ``"s"``).
        polarity_encoding: ``"0/1"``, ``"-1/+1"`` or ``"bit"``.
        decoder: what decodes it (e.g. ``"aedat 2.3.0"``, ``"panoscan numba EVT 3.0"``).
        count: events in the file when known without decoding it (arrays), else None.
        header: the text header (RAW) or stream description (AEDAT4).
    """

    path: Path
    format: str
    layout: str
    size: tuple[int, int] | None
    t_unit: str
    polarity_encoding: str
    decoder: str
    count: int | None = None
    header: dict[str, Any] = field(default_factory=dict)
    _chunks: Callable[[int], Iterator[np.ndarray]] | None = field(default=None, repr=False)

    def chunks(self, chunk_events: int = DEFAULT_CHUNK) -> Iterator[np.ndarray]:
        """Yield the file's events in chunks of at most ``chunk_events`` (file order, file time base, us).

        Raises:
            PanoScanError: corrupt or truncated data (naming the byte offset or event index).
        """
        if int(chunk_events) < 16:
            raise PanoScanError(f"chunk_events must be >= 16, got {chunk_events}")
        if self._chunks is None:
            raise PanoScanError(f"{self.path}: an EventFile made without a decoder; use open_event_file")
        return self._chunks(int(chunk_events))

