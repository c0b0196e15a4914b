"""``es-icp-accumulate``: the event image mapped with the method's own ES-ICP trajectory (no ground truth).

The scene's events are tracked by :func:`baselines.es_icp.run`; the same events are then voted onto the
panorama with that trajectory (:func:`benchmark.images.accumulate_events`, as ``accumulate`` does with the
ground truth) and normalised. Luma, mask and trajectory are in the method's own world frame (the camera at
the first event frame); the harness gauge-aligns before scoring, so ``rotation_rmse`` measures ES-ICP.
Recorded extras: the tracker's statistics (frames, failed frames, keyframes, map size, timings).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from baselines.es_icp.config import EsIcpConfig
from benchmark.api import Method, Reconstruction, Scene
from benchmark.images import accumulate_events, normalise_event_map
from panoscan.errors import PanoScanError

__all__ = ["EsIcpAccumulate", "EsIcpAccumulateConfig"]


@dataclass(frozen=True)
class EsIcpAccumulateConfig:
    """Parameters of the ES-ICP event image.

    Attributes:
        es_icp: the tracker's configuration (:class:`baselines.es_icp.EsIcpConfig`).
        percentile: the percentile of the non-zero pixels that maps to full scale.
        bilinear: bilinear voting (else the nearest pixel).
        batch: events sharing one rotation when mapped.
        mask: ``coverage`` (pixels the camera saw along the estimated trajectory) or ``events``.
    """

    es_icp: EsIcpConfig = field(default_factory=EsIcpConfig)
    percentile: float = 99.0
    bilinear: bool = True
    batch: int = 100
    mask: str = "coverage"

    def __post_init__(self) -> None:
        if isinstance(self.es_icp, dict):
            from panoscan.config import from_dict

            object.__setattr__(self, "es_icp", from_dict(EsIcpConfig, self.es_icp))
        if not 0 < self.percentile <= 100:
            raise PanoScanError(f"es-icp-accumulate: percentile must be in (0, 100], got {self.percentile}")
        if self.batch < 1:
            raise PanoScanError(f"es-icp-accumulate: batch must be >= 1, got {self.batch}")
        if self.mask not in ("coverage", "events"):
            raise PanoScanError(f"es-icp-accumulate: mask must be one of coverage, events, got {self.mask!r}")


class EsIcpAccumulate(Method):
    """Event image along the method's own ES-ICP trajectory (no ground-truth poses)."""

    name = "es-icp-accumulate"
    requires = ()
    uses_gt_poses = False
    Config = EsIcpAccumulateConfig
    version = "1"

    @staticmethod
    def estimate_trajectory(events: Any, camera: Any, config: Any = None) -> tuple[Any, Any]:
        """The trajectory-only front-end ``(t_us, q)`` (:func:`baselines.es_icp.estimate`).

        ``panoscan capture --poses es-icp`` reaches it through the registry (``methods`` entry
        ``es-icp-accumulate``), so the pipeline never imports baselines.
        """
        from baselines.es_icp.frontend import estimate

        return estimate(events, camera, config)

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Track, then accumulate and normalise the scene's events along the estimate."""
        from baselines.es_icp.frontend import run

        cfg = self.config
        h, w = scene.pano_shape
        with self.stage("es_icp"):
            result = run(scene, config=cfg.es_icp)
        traj = result.trajectory
        with self.stage("map_events"):
            emap = accumulate_events(scene, (h, w), bilinear=cfg.bilinear, batch=cfg.batch,
                                     chunk=cfg.es_icp.chunk, trajectory=traj)
        with self.stage("normalise"):
            luma = normalise_event_map(emap, cfg.percentile)
        with self.stage("mask"):
            if cfg.mask == "events":
                mask = emap != 0
            else:
                from panoscan.geometry import coverage_mask, quat_to_matrix

                mask = coverage_mask(scene.camera, quat_to_matrix(traj[1]), h, w).astype(bool)
        stats = {k: v for k, v in result.stats.items() if isinstance(v, (int, float, str))}
        return Reconstruction(luma=luma, mask=mask, trajectory=traj, extra={"es_icp": stats})
