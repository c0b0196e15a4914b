"""``accumulate``: the event image: events mapped onto the panorama with the ground-truth trajectory.

Each event is mapped to its world direction with the ground-truth rotation at its time (one rotation per
batch of events, see :func:`panoscan.geometry.event_map`) and voted (bilinear or nearest) into the
equirectangular panorama. The map is normalised to [0, 1] by :func:`benchmark.images.normalise_event_map`:
counts divided by a high percentile of the non-zero pixels (clipped), or, signed, polarity sums around
mid-grey. This is the "event image" of the paper's figures, not an intensity reconstruction: it is the
reference point that shows what the raw events carry. It reads the ground-truth poses
(``uses_gt_poses = True``), so the leaderboard marks it. Recorded extras: ``events_mapped`` (the number of
events accumulated: every event of the scene) and ``pixels_with_events`` (panorama pixels that got a vote).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmark.api import Method, Reconstruction, Scene
from benchmark.images import accumulate_events, normalise_event_map
from panoscan.errors import PanoScanError

__all__ = ["Accumulate", "AccumulateConfig", "MASK_MODES"]

MASK_MODES: tuple[str, ...] = ("coverage", "events", "all")


@dataclass(frozen=True)
class AccumulateConfig:
    """Parameters of the event image.

    Attributes:
        percentile: the percentile of the non-zero pixels (of ``|E|`` when signed) that maps to full scale.
        signed: sum polarities (mid-grey = no change) instead of counting events.
        bilinear: bilinear voting (else the nearest pixel).
        batch: events sharing one rotation (at the batch's mid time).
        mask: the validity mask: ``coverage`` (pixels the camera saw along the trajectory), ``events``
            (pixels that received an event) or ``all``.
        chunk: events read per step (bounds memory).
    """

    percentile: float = 99.0
    signed: bool = False
    bilinear: bool = True
    batch: int = 100
    mask: str = "coverage"
    chunk: int = 1_000_000

    def __post_init__(self) -> None:
        if not 0 < self.percentile <= 100:
            raise PanoScanError(f"accumulate: percentile must be in (0, 100], got {self.percentile}")
        if self.batch < 1 or self.chunk < 1:
            raise PanoScanError(f"accumulate: batch and chunk must be >= 1, got {self.batch}, {self.chunk}")
        if self.mask not in MASK_MODES:
            raise PanoScanError(f"accumulate: mask must be one of {', '.join(MASK_MODES)}, got {self.mask!r}")


class Accumulate(Method):
    """Event image: events accumulated on the panorama with the ground-truth trajectory (GT poses)."""

    name = "accumulate"
    requires = ()
    uses_gt_poses = True
    Config = AccumulateConfig
    version = "1"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Accumulate and normalise the scene's events."""
        cfg = self.config
        h, w = scene.pano_shape
        with self.stage("load_trajectory"):
            traj = scene.trajectory
        with self.stage("map_events"):
            emap = accumulate_events(scene, (h, w), signed=cfg.signed, bilinear=cfg.bilinear, batch=cfg.batch,
                                     chunk=cfg.chunk, trajectory=traj)
        with self.stage("normalise"):
            luma = normalise_event_map(emap, cfg.percentile, signed=cfg.signed)
        with self.stage("mask"):
            if cfg.mask == "all":
                mask = np.ones((h, w), dtype=bool)
            elif cfg.mask == "events":
                mask = emap != 0
            else:
                from panoscan.geometry import coverage_mask

                mask = coverage_mask(scene.camera, np.asarray(traj[1]), h, w).astype(bool)
        # every event read is mapped (one vote, or four bilinear ones, per event); the pixel count is apart
        return Reconstruction(luma=luma, mask=mask, extra={"events_mapped": int(scene.num_events),
                                                           "pixels_with_events": int(np.count_nonzero(emap))})
