"""Procedural 3-D worlds (street, park, room) path-traced by Mitsuba 3 into equirectangular panoramas.

``ProceduralSource`` is the ``procedural`` scene source (registry group ``scenes``). Mitsuba is imported
only when a panorama is rendered.
"""

from renderers.procedural.source import (
    FAMILIES,
    GENERATOR_VERSION,
    Y_WHITE_PERCENTILE,
    ProceduralConfig,
    ProceduralSource,
    make_world,
    world_rng,
)

__all__ = ["FAMILIES", "GENERATOR_VERSION", "Y_WHITE_PERCENTILE", "ProceduralConfig", "ProceduralSource",
           "make_world", "world_rng"]
