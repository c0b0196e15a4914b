"""The configuration of the reference-free metrics: the sensor transform and the event context's settings."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from panoscan.errors import PanoScanError, unknown_name

TRANSFORMS: tuple[str, ...] = ("sensor", "linear", "log")
REGISTERS: tuple[str, ...] = ("none", "yaw", "so3")
FLOWS: tuple[str, ...] = ("tensor", "isotropic")
JS_MODES: tuple[str, ...] = ("spatial", "histogram")
#: Bumped whenever the cached event-side arrays would change for the same inputs.
CONTEXT_VERSION = 1
_GRAD_EPS = 1e-9



# ----------------------------------------------------------------------------------------------- configs
LIN_LOG_FORMS: tuple[str, ...] = ("chord", "tangent")


@dataclass(frozen=True)
class SensorTransform:
    """The brightness transform the events came from (used by ``transform="sensor"``).

    ``X = dn_white * sRGB_EOTF(clip(I, 0, 1))`` is the sensor intensity of luma I; with knee
    ``k = lin_log_threshold``, ``L = log X`` above the knee and, below it, v2e's chord ``X log(k) / k``
    (``form="chord"``) or the PanoScan simulator's tangent ``log(k) + (X - k) / k`` (``form="tangent"``);
    ``k = 0`` is a pure log with X floored at 1e-6.

    Attributes:
        dn_white: sensor intensity of Y_white, i.e. of luma 1 (v2e: 255 DN).
        lin_log_threshold: the lin-log knee in the same units (v2e: 20 DN).
        form: ``"chord"`` (v2e) or ``"tangent"`` (the PanoScan simulator).
        log_eps: offset of the ``"log"`` transform, ``log(I + log_eps)`` (EKLT).
    """

    dn_white: float = 255.0
    lin_log_threshold: float = 20.0
    form: str = "chord"
    log_eps: float = 0.01

    def __post_init__(self) -> None:
        for name, low in (("dn_white", 0.0), ("lin_log_threshold", None), ("log_eps", 0.0)):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            ok = ok and (value > low if low is not None else value >= 0)
            if not ok:
                bound = "> 0" if low is not None else ">= 0"
                raise PanoScanError(f"SensorTransform.{name} must be a finite number {bound}, got {value!r}")
        _check_choice("lin-log form", self.form, LIN_LOG_FORMS)

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any] | None) -> SensorTransform:
        """The transform of a PanoScan scene from its root attributes (the defaults when they are absent).

        A scene written by ``panoscan generate`` stores ``white_level`` (linear luminance is scaled by
        ``white_level / y_white`` before the simulator; older files: ``dn_white``) and ``simulator`` (the
        SimulatorConfig dict, with ``intensity_scale`` and ``lin_log_threshold`` in the simulator's units):
        then ``dn_white`` here is their product and ``form`` is ``"tangent"``.
        """
        attrs = dict(attrs or {})
        sim = attrs.get("simulator")
        if isinstance(sim, str):
            try:
                sim = json.loads(sim)
            except ValueError:
                sim = None
        if not isinstance(sim, dict) or "lin_log_threshold" not in sim:
            return cls()

        def num(d: dict[str, Any], key: str, default: float) -> float:
            v = d.get(key, default)
            return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else default

        scale = num(attrs, "white_level", num(attrs, "dn_white", 1.0)) * num(sim, "intensity_scale", 1.0)
        return cls(dn_white=scale, lin_log_threshold=num(sim, "lin_log_threshold", 0.0), form="tangent")


@dataclass(frozen=True)
class ContextConfig:
    """How the event-side inputs are built.

    Attributes:
        blur_sigma: Gaussian sigma (px) of the normalised blur (CMax-SLAM's IWE blur; 0 disables it).
        batch: events sharing one rotation (at the batch's mid time), as EMBA / CMax-SLAM.
        chunk: events read and mapped at a time (memory bound).
        max_step_px: largest footprint motion (panorama px) of one motion-tensor time step.
        max_step_s: longest motion-tensor time step (follows the trajectory's curvature).
        min_cos_lat: latitudes with cos below this are treated as this when sizing time steps (the few
            near-polar pixels then move more than ``max_step_px`` per step).
        coverage_fraction: Omega0 keeps pixels with S above this fraction of the median of S > 0.
        hot_pixel_filter: drop sensor pixels whose count exceeds Q3 + ``hot_pixel_iqr`` IQR.
        hot_pixel_iqr: the filter's IQR multiple.
        max_pairs: event pairs kept for E-PE (evenly subsampled; 0 disables E-PE).
    """

    blur_sigma: float = 1.0
    batch: int = 100
    chunk: int = 2_000_000
    max_step_px: float = 2.0
    max_step_s: float = 0.1
    min_cos_lat: float = 0.1
    coverage_fraction: float = 0.05
    hot_pixel_filter: bool = False
    hot_pixel_iqr: float = 10.0
    max_pairs: int = 500_000

    def __post_init__(self) -> None:
        checks = {
            "blur_sigma": self.blur_sigma >= 0, "batch": self.batch >= 1, "chunk": self.chunk >= 1,
            "max_step_px": self.max_step_px > 0, "max_step_s": self.max_step_s > 0,
            "min_cos_lat": 0 < self.min_cos_lat <= 1, "coverage_fraction": 0 <= self.coverage_fraction < 1,
            "hot_pixel_iqr": self.hot_pixel_iqr > 0, "max_pairs": self.max_pairs >= 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise PanoScanError(f"ContextConfig.{name} out of range: {getattr(self, name)!r}")


def _check_choice(kind: str, value: str, known: tuple[str, ...]) -> None:
    if value not in known:
        raise unknown_name(kind, value, known)
