"""The DVS pixel model: linear-luminance frames and their times in, events out.

Knows no files, renderers or panoramas. ``from simulator import SimulatorConfig, EventSimulator, simulate``.
"""

from simulator.config import PRESET_NAMES, RandomizationRanges, SimulatorConfig
from simulator.engine import EventSimulator, simulate

__all__ = ["SimulatorConfig", "RandomizationRanges", "PRESET_NAMES", "EventSimulator", "simulate"]
