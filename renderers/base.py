"""The renderer plugin base class (registry group ``renderers``; docs/PLUGINS.md).

A renderer turns a panorama, a camera and rotations into linear-luminance frames. It is a
:class:`panoscan.plugins.Plugin` (``name``, ``requires``, ``Config``, ``version``, ``from_config``) with one
method, :meth:`Renderer.render`, whose ``out`` parameter is part of the contract: the generator passes a
reusable frame buffer, and a renderer may fill it (and return it) or ignore it and return new frames.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from panoscan.plugins import Plugin

__all__ = ["Renderer"]


class Renderer(Plugin):
    """Base class of renderers: ``render(panorama, camera, rotations, out=None) -> frames``."""

    def render(self, panorama: np.ndarray, camera: Any, rotations: np.ndarray, out: np.ndarray | None = None
               ) -> np.ndarray:
        """Render one frame per rotation.

        Args:
            panorama: H x 2H float32 linear luminance (docs/FORMAT.md equirectangular mapping).
            camera: a :class:`panoscan.geometry.Camera`.
            rotations: N x 3 x 3 camera-to-world rotations.
            out: an optional N x h x w float32 buffer the renderer may fill; the frames returned are what
                counts (``out`` itself or a new array).

        Returns:
            N x h x w float32 frames.
        """
        raise NotImplementedError(f"{type(self).__name__} does not implement render()")
