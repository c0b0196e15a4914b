"""E2Pano (the paper's method): spherical event mapping, Event Enhancement Module, Learned Spherical Reconstruction.

- :mod:`baselines.e2pano.mapping`: events -> equirectangular event map + geometry channel (numba; pure).
- :mod:`baselines.e2pano.features`: the network's inputs and the exact augmentations (pure numpy).
- :mod:`baselines.e2pano.model`: the torch network (enhancement, frozen encoder, transformer decoder, head).
- :mod:`baselines.e2pano.training`: the Trainer for ``panoscan train e2pano`` (configs ``cpu``, ``paper``, ``tiny``).
- :mod:`baselines.e2pano.plugin`: the methods ``e2pano`` (ES-ICP front-end) and ``e2pano-gtpose`` (GT poses).

Importing this package imports neither torch nor numba.
"""

from baselines.e2pano.plugin import E2Pano, E2PanoConfig, E2PanoGTPose

__all__ = ["E2Pano", "E2PanoGTPose", "E2PanoConfig"]
