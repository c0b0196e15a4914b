"""``gray``: a constant panorama, the floor every real method must beat."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import PanoScanError

__all__ = ["Gray", "GrayConfig"]


@dataclass(frozen=True)
class GrayConfig:
    """Parameters of the constant panorama.

    Attributes:
        value: the constant luma in [0, 1].
    """

    value: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.value <= 1.0:
            raise PanoScanError(f"gray: value must be in [0, 1], got {self.value}")


class Gray(Method):
    """Constant mid-grey panorama, valid everywhere; reads no events (the floor to beat)."""

    name = "gray"
    requires = ()
    uses_gt_poses = False
    Config = GrayConfig
    version = "1"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Return the constant panorama."""
        h, w = scene.pano_shape
        return Reconstruction(luma=np.full((h, w), self.config.value, dtype=np.float32),
                              mask=np.ones((h, w), dtype=bool))
