"""Scene sources and renderers: rotations + camera in, linear-luminance frames out.

Renderers (registry group ``renderers``): ``remap`` (fast, numba) and ``mitsuba`` (the reference). Each
derives :class:`renderers.base.Renderer` (the plugin protocol: ``name``, ``requires``, a frozen ``Config``
dataclass, ``version``, ``from_config``) and has ``render(panorama, camera, rotations, out=None) -> frames``.
Scene sources (group ``scenes``): see :func:`renderers.sources.open_source`. Nothing heavy is imported here.
"""

from __future__ import annotations

from typing import Any

from panoscan import registry

__all__ = ["create"]


def create(name: str, **config: Any) -> Any:
    """A renderer from the registry, configured by keyword fields of its ``Config``.

    Raises:
        UnknownNameError: no renderer of that name (the message lists the known ones).
        UnknownNameError / PanoScanError: a config field is unknown or has a bad value.
    """
    cls = registry.get("renderers", name)
    return cls(**config)
