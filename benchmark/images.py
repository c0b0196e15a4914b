"""Event images and 8-bit PNGs: re-exported from :mod:`panoscan.images` (the core), where they live."""

from panoscan.images import accumulate_events, normalise_event_map, read_png, to_u8, write_png

__all__ = ["normalise_event_map", "accumulate_events", "to_u8", "write_png", "read_png"]
