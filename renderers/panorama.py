"""The panorama a scene source yields, and the protocol scene sources follow."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Panorama", "SceneSource"]


@dataclass(frozen=True, eq=False)
class Panorama:
    """One equirectangular scene (docs/FORMAT.md mapping), linear light.

    Attributes:
        id: stable identifier (file stem, or ``procedural-<family>-<hash>``).
        luminance: H x W float32 relative linear luminance (Rec.709 Y), W = 2H.
        sha256: hex digest of the source bytes, or of the generating parameters.
        rgb: H x W x 3 float32 linear RGB when the source has colour, else None.
        y_white: the linear luminance displayed as white in the ground-truth luma (1 for LDR sources,
            a high percentile for HDR ones).
        meta: JSON-able facts about the source (path, family, parameters, original size, ...).
    """

    id: str
    luminance: np.ndarray
    sha256: str
    rgb: np.ndarray | None = None
    y_white: float = 1.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the panorama."""
        return tuple(self.luminance.shape[:2])  # type: ignore[return-value]


@runtime_checkable
class SceneSource(Protocol):
    """A source of panoramas (registry group ``panoscan.scenes``).

    ``panorama(index, seed)`` must be deterministic: the same (index, seed) gives the same panorama in any
    process. A source may also take ``visible=(v0, v1)``, the band of heights (fractions, 0 = top) that the
    scan's views sample: ``panoscan generate`` passes it to sources whose ``panorama`` has that keyword, so
    an expensive source can render the rest cheaply (and say so in ``meta["full_rows"]``). ``len(source)`` is the number of distinct panoramas, or None when unbounded (procedural).
    """

    name: str
    requires: tuple[str, ...]

    def __len__(self) -> int:
        """Number of distinct panoramas."""
        ...

    def panorama(self, index: int, seed: int) -> Panorama:
        """The panorama for one scene index and seed."""
        ...
