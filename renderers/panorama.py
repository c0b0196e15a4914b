"""The panorama a scene source yields, and the protocol scene sources follow."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Panorama", "SceneSource", "check_scene_source", "takes_visible_band"]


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
    """A source of panoramas (registry group ``panoscan.scenes``), with its capabilities declared.

    ``panorama(index, seed)`` must be deterministic: the same (index, seed) gives the same panorama in any
    process. ``len(source)`` is the number of distinct panoramas.

    ``accepts_visible`` declares whether ``panorama`` also takes ``visible=(v0, v1)``, the band of heights
    (fractions, 0 = top) that the scan's views sample: ``panoscan generate`` passes it to the sources that
    declare ``accepts_visible = True``, so an expensive source can render the rest cheaply (and say so in
    ``meta["full_rows"]``). The generator reads the declaration (:func:`takes_visible_band`), never the
    method's signature; a source written before the attribute existed is handled there.
    """

    name: str
    requires: tuple[str, ...]
    accepts_visible: bool

    def __len__(self) -> int:
        """Number of distinct panoramas."""
        ...

    def panorama(self, index: int, seed: int) -> Panorama:
        """The panorama for one scene index and seed."""
        ...


def _parameters(fn: Any) -> dict[str, Any] | None:
    """``fn``'s parameters by name (``inspect.Parameter``), or None when its signature cannot be read."""
    import inspect

    try:
        return dict(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return None


def check_scene_source(source: Any, what: str = "scene source") -> None:
    """Refuse an object that cannot serve as a :class:`SceneSource`, with what it lacks.

    Checks that ``panorama`` is callable and that ``accepts_visible``, when declared, is a bool that the
    ``panorama`` signature honours (see :func:`takes_visible_band`).

    Raises:
        PanoScanError: no callable ``panorama``, or a wrong ``accepts_visible`` declaration.
    """
    from panoscan.errors import PanoScanError

    if not callable(getattr(source, "panorama", None)):
        raise PanoScanError(f"{what} {type(source).__name__}: has no panorama(index, seed) method (a scene "
                            "source follows renderers.panorama.SceneSource: name, requires, accepts_visible, "
                            "__len__, panorama)")
    takes_visible_band(source)


_WARNED: set[type] = set()


def takes_visible_band(source: Any) -> bool:
    """Whether ``source.panorama`` is to be given ``visible=(v0, v1)``: the source's ``accepts_visible``.

    A source of the older shape, which declares nothing, keeps working as before: it gets the band when its
    ``panorama`` has a ``visible`` keyword, with a ``DeprecationWarning`` (once per class) asking it to
    declare ``accepts_visible``; otherwise it renders whole panoramas.

    Raises:
        PanoScanError: ``accepts_visible`` is not a bool, or is True while ``panorama`` takes no ``visible``
            keyword (the generator's call would fail on the first scene).
    """
    import warnings

    from panoscan.errors import PanoScanError

    cls = type(source)
    declared = getattr(source, "accepts_visible", None)
    params = _parameters(getattr(source, "panorama", None))
    if declared is None:  # the older shape: a `visible` parameter (by name, as before) means it takes one
        takes = params is not None and "visible" in params
        if takes and cls not in _WARNED:
            _WARNED.add(cls)
            warnings.warn(f"scene source {cls.__name__}: declare `accepts_visible = True` (renderers.panorama."
                          "SceneSource); a panorama() with a `visible` keyword but no declaration is "
                          "recognised by its signature only for now", DeprecationWarning, stacklevel=2)
        return takes
    if not isinstance(declared, bool):
        raise PanoScanError(f"scene source {cls.__name__}: accepts_visible must be True or False, got "
                            f"{declared!r}")
    keyword = params is None or any(
        (p.name == "visible" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)) or p.kind == p.VAR_KEYWORD
        for p in params.values())
    if declared and not keyword:
        raise PanoScanError(f"scene source {cls.__name__}: declares accepts_visible = True, but its panorama() "
                            "takes no `visible` keyword (add `visible: tuple[float, float] | None = None`, or "
                            "declare accepts_visible = False)")
    return declared
