"""Metrics: pure functions on arrays, each also registered as a :class:`benchmark.metrics.base.Metric`.

The public functions are imported lazily (PEP 562), so ``import benchmark.metrics`` pulls in neither torch
nor scipy: ``from benchmark.metrics import lpips`` imports :mod:`benchmark.metrics.lpips_alex`, which
imports torch only when it runs. (The modules are named ``lpips_alex`` and ``brisque_live`` rather than
``lpips`` and ``brisque`` so that importing a submodule never shadows the function of the same name.)
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> "submodule:attribute"
_LAZY: dict[str, str] = {
    "psnr": "full_reference:psnr",
    "ssim": "full_reference:ssim",
    "align": "full_reference:align",
    "score_full_reference": "full_reference:score_full_reference",
    "lpips": "lpips_alex:lpips",
    "brisque": "brisque_live:brisque",
    "brisque_panorama": "brisque_live:brisque_panorama",
    "js_divergence": "reference_free:js_divergence",
    "e_align": "reference_free:e_align",
    "rotation_rmse": "trajectory:rotation_rmse",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, _, attr = _LAZY[name].partition(":")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
