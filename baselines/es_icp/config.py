"""The ES-ICP configuration: every default lives here, once."""

from __future__ import annotations

from dataclasses import dataclass

from panoscan.errors import PanoScanError

__all__ = ["EsIcpConfig"]


@dataclass(frozen=True)
class EsIcpConfig:
    """Parameters of the ES-ICP rotation front-end (EROAM's values unless said otherwise).

    Attributes:
        frame_events: events per frame (EROAM: <= 1500).
        min_frame_events: a last, shorter frame is dropped below this.
        neighbours: map points that define a line (EROAM: 5).
        max_iterations: Gauss-Newton iterations per frame (EROAM: <= 8).
        eps: stop when the update's norm (rad) falls below it (EROAM: 5e-6).
        min_inliers: fewer inliers and the frame keeps the constant-velocity guess (counted as a failure).
        line_tol_deg: every neighbour must lie within this angle of its fitted line (EROAM: 0.0005 on the
            squared distance, ~1.3 deg).
        residual_tol_deg: a point farther from its line than this is an outlier in the step.
        reassociate_deg: neighbours are searched again once the pose has turned this much since the last
            search (0: at every iteration, as EROAM does; then the associations keep flipping between nearly
            equal neighbours and Gauss-Newton rarely meets ``eps`` within 8 iterations). The default, half
            the map's ~0.2-deg point spacing, searches once per frame after a good constant-velocity guess:
            8x fewer searches for the same accuracy (tests/perf/perf_es_icp.py).
        neighbour_radius_deg: neighbours are searched within this angle only (a bound that ends searches in
            parts of the view the map does not hold yet; no line is fitted where fewer are found).
        keyframe_deg: a frame that has turned this much from the last keyframe is added to the map
            (EROAM: 1-2 deg).
        cell_deg: the density-control cell (EROAM: 5-deg latitude / longitude cells).
        cell_capacity: points a cell on the equator may hold; ``capacity cos(latitude)`` elsewhere (400-800).
        min_cell_capacity: the floor of a cell's capacity near the poles.
        local_margin_deg: the k-d tree holds the map points within the camera's half-diagonal field of view
            plus this margin of the optical axis; it is rebuilt at every keyframe (so the view can move
            ``margin - keyframe_deg`` before a point it needs is missing).
        leaf_size: k-d tree bucket size.
        motion_compensation: rotate each event to the frame's mid time with the last angular velocity.
        constant_velocity: start each frame from the constant-velocity guess (else from the last pose).
        chunk: events read from a scene per step (bounds memory).
    """

    frame_events: int = 1500
    min_frame_events: int = 200
    neighbours: int = 5
    max_iterations: int = 8
    eps: float = 5e-6
    min_inliers: int = 10
    line_tol_deg: float = 1.0
    residual_tol_deg: float = 1.0
    reassociate_deg: float = 0.1
    neighbour_radius_deg: float = 1.0
    keyframe_deg: float = 1.5
    cell_deg: float = 5.0
    cell_capacity: int = 600
    min_cell_capacity: int = 10
    local_margin_deg: float = 4.0
    leaf_size: int = 8
    motion_compensation: bool = True
    constant_velocity: bool = True
    chunk: int = 1_000_000

    def __post_init__(self) -> None:
        ints = {"frame_events": 1, "min_frame_events": 1, "neighbours": 3, "max_iterations": 1, "min_inliers": 1,
                "cell_capacity": 1, "min_cell_capacity": 1, "leaf_size": 1, "chunk": 1}
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise PanoScanError(f"es-icp: {name} must be an integer >= {low}, got {value!r}")
        positive = ("eps", "line_tol_deg", "residual_tol_deg", "neighbour_radius_deg", "keyframe_deg", "cell_deg", "local_margin_deg")
        for name in positive:
            if not float(getattr(self, name)) > 0:
                raise PanoScanError(f"es-icp: {name} must be > 0, got {getattr(self, name)!r}")
        if not float(self.reassociate_deg) >= 0:
            raise PanoScanError(f"es-icp: reassociate_deg must be >= 0, got {self.reassociate_deg!r}")
        if self.cell_deg > 90 or 180 % self.cell_deg or 360 % self.cell_deg:
            raise PanoScanError(f"es-icp: cell_deg must divide 180 (e.g. 2, 2.5, 5, 10), got {self.cell_deg!r}")
        if self.local_margin_deg <= self.keyframe_deg:
            raise PanoScanError(f"es-icp: local_margin_deg ({self.local_margin_deg}) must exceed keyframe_deg "
                                f"({self.keyframe_deg}): the map tree would miss points before it is rebuilt")
