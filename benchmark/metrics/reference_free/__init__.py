"""The reference-free metrics: event-image agreement without a ground-truth panorama (docs/METRICS.md).

The package's rooms: :mod:`.config` (the sensor transform and the context's settings), :mod:`.maps` (pure
map functions), :mod:`.context` (:class:`EventContext`: the event side, built once per scene and cached),
:mod:`.motion` (the motion tensor of a trajectory), :mod:`.density` (predicted and observed densities),
:mod:`.registration` (aligning a prediction to the events) and :mod:`.metrics` (E_align, JS, E_PE).
"""

from benchmark.metrics.reference_free.config import (
    CONTEXT_VERSION,
    FLOWS,
    JS_MODES,
    LIN_LOG_FORMS,
    REGISTERS,
    TRANSFORMS,
    ContextConfig,
    SensorTransform,
)
from benchmark.metrics.reference_free.context import EventContext
from benchmark.metrics.reference_free.density import masks_for, observed_density, predicted_density
from benchmark.metrics.reference_free.maps import (
    e_align_maps,
    erode,
    gaussian_blur,
    image_gradient,
    js_bits,
    js_maps,
    pixel_weights,
    sensor_transform,
)
from benchmark.metrics.reference_free.metrics import (
    E_ALIGN,
    E_PE,
    JS_DIVERGENCE,
    e_align,
    e_pe,
    evaluate,
    js_chance_level,
    js_divergence,
    pe_cosine,
)
from benchmark.metrics.reference_free.motion import motion_tensor
from benchmark.metrics.reference_free.registration import _euler, _fourier_shift_u, _rotate_pano

__all__ = [
    "TRANSFORMS", "REGISTERS", "FLOWS", "JS_MODES", "LIN_LOG_FORMS", "CONTEXT_VERSION", "SensorTransform",
    "ContextConfig", "EventContext", "sensor_transform", "image_gradient", "gaussian_blur", "erode",
    "pixel_weights", "e_align_maps", "js_maps", "js_bits", "predicted_density", "observed_density", "masks_for",
    "motion_tensor", "e_align", "js_divergence", "js_chance_level", "e_pe", "pe_cosine", "evaluate",
    "E_ALIGN", "JS_DIVERGENCE", "E_PE", "_euler", "_fourier_shift_u", "_rotate_pano",
]
