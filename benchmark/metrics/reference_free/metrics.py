"""The reference-free metrics a user calls (docs/METRICS.md): E_align, JS divergence, E_PE."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from benchmark.metrics.base import Metric
from benchmark.metrics.reference_free.config import _GRAD_EPS, JS_MODES, _check_choice
from benchmark.metrics.reference_free.density import _event_side, _prepare, _valid
from benchmark.metrics.reference_free.maps import _js_histogram, e_align_maps, js_maps, sensor_transform
from benchmark.metrics.reference_free.registration import _prepared
from panoscan.errors import PanoScanError

if TYPE_CHECKING:
    from benchmark.metrics.reference_free.context import EventContext


# --------------------------------------------------------------------------------------- user functions
def e_align(pred: np.ndarray, context: EventContext, mask: np.ndarray | None = None, *,
            transform: str = "sensor", register: str = "none", flow: str = "tensor",
            blur_sigma: float | None = None) -> float:
    """E-Align: w-weighted Pearson correlation of predicted and observed per-pass event densities.

    Higher is better, range [-1, 1]; 0 for a constant image. See the module docstring for P_n, E_n and Omega.

    Args:
        pred: H x W (or H x W x 3) reconstruction in [0, 1]; NaN pixels count as invalid.
        context: the scene's :class:`EventContext`.
        mask: the method's validity mask (ANDed with the event-side masks).
        transform: brightness transform ``"sensor"`` (the simulator's lin-log), ``"linear"`` or ``"log"``.
        register: ``"none"``, ``"yaw"`` or ``"so3"`` (maximise over small global offsets).
        flow: ``"tensor"`` (gradients projected on the motion) or ``"isotropic"``.
        blur_sigma: None uses the context's.
    """
    Pn, En, om, w, _ = _prepared(pred, context, mask, transform, flow, blur_sigma, register)
    return e_align_maps(Pn, En, w, om)


def js_divergence(pred: np.ndarray, context: EventContext, mask: np.ndarray | None = None, *,
                  transform: str = "sensor", register: str = "none", flow: str = "tensor",
                  blur_sigma: float | None = None, mode: str = "spatial") -> float:
    """JS divergence (bits) between predicted and observed event densities as spatial distributions.

    Lower is better, range [0, 1]; a constant image gets the scene's chance level (:func:`js_chance_level`).
    Arguments as :func:`e_align` (registration picks the offset by E-Align); ``mode="histogram"`` is the
    rejected value-histogram reading, kept only as the paper-literal option.
    """
    _check_choice("JS mode", mode, JS_MODES)
    Pn, En, om, w, _ = _prepared(pred, context, mask, transform, flow, blur_sigma, register)
    if mode == "histogram":
        return _js_histogram(Pn, En, w, om)
    return js_maps(Pn, En, w, om)


def js_chance_level(context: EventContext, mask: np.ndarray | None = None,
                    blur_sigma: float | None = None) -> float:
    """JS_0 = JS(w / sum w, q): the JS divergence of a constant image on the masks of ``mask``."""
    if mask is None and blur_sigma is None:
        om, En = context.omega, context.E_n
    else:
        sigma = context.config.blur_sigma if blur_sigma is None else float(blur_sigma)
        side = _event_side(context, None if mask is None else np.asarray(mask, dtype=bool), sigma)
        return js_maps(np.zeros_like(side.En), side.En, side.w, side.om)
    return js_maps(np.zeros_like(En), En, context.w, om)


def e_pe(pred: np.ndarray, context: EventContext, mask: np.ndarray | None = None, *,
         transform: str = "sensor", max_dp_px: float = 10.0) -> float:
    """E-PE: cosine between summed event polarities and predicted brightness changes of event pairs.

    ``sum o_j c_j / sqrt(sum o_j^2 sum c_j^2)`` with ``c_j = L(m_j) - L(m_{j-1})`` sampled bilinearly (wrap
    in u); pairs with |dp| > ``max_dp_px`` or < 1e-6 px, or an end outside Omega0, are dropped. Higher is
    better, [-1, 1]; 0 for a constant image; 1 - E-PE^2 is the C-optimal normalised EMBA/EPBA error.

    Raises:
        PanoScanError: the context holds no event pairs (built with ``max_pairs=0``).
    """
    if context.pairs is None or len(context.pairs) == 0:
        raise PanoScanError("E-PE: the event context holds no event pairs (build it with max_pairs > 0)")
    I = _prepare(pred, context)
    valid = _valid(I, mask)
    om0 = _event_side(context, valid, context.config.blur_sigma).om0
    L = sensor_transform(np.where(np.isfinite(I), I, 0.5), transform, context.sensor)
    pr = context.pairs.astype(np.float64)
    u0, v0, u1, v1, o = pr.T
    du = np.mod(u1 - u0 + context.W / 2, context.W) - context.W / 2
    dp = np.hypot(du, v1 - v0)
    keep = (dp <= max_dp_px) & (dp >= 1e-6)
    la, ina = _bilinear(L, u0, v0, om0)
    lb, inb = _bilinear(L, u1, v1, om0)
    keep &= ina & inb
    c = lb[keep] - la[keep]
    c[np.abs(c) < _GRAD_EPS] = 0.0  # interpolation round-off of a flat image, as for the gradients
    return pe_cosine(o[keep], c)


def pe_cosine(o: np.ndarray, c: np.ndarray) -> float:
    """``sum o c / sqrt(sum o^2 sum c^2)``, 0 when either side is all zero (the E-PE formula)."""
    o = np.asarray(o, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    if o.shape != c.shape:
        raise PanoScanError(f"E-PE: o and c differ in shape: {o.shape} vs {c.shape}")
    den = math.sqrt(float((o * o).sum()) * float((c * c).sum()))
    return float(np.clip((o * c).sum() / den, -1, 1)) if den > 0 else 0.0


def _bilinear(L: np.ndarray, u: np.ndarray, v: np.ndarray, inside: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    H, W = L.shape
    x = u - 0.5
    y = v - 0.5
    j0 = np.floor(x).astype(np.int64)
    i0 = np.floor(y).astype(np.int64)
    fx, fy = x - j0, y - i0
    ok = (i0 >= 0) & (i0 + 1 < H)
    i0c = np.clip(i0, 0, H - 2)
    ja, jb = np.mod(j0, W), np.mod(j0 + 1, W)
    val = ((1 - fx) * (1 - fy) * L[i0c, ja] + fx * (1 - fy) * L[i0c, jb] + (1 - fx) * fy * L[i0c + 1, ja]
           + fx * fy * L[i0c + 1, jb])
    near_i = np.clip(np.floor(v).astype(np.int64), 0, H - 1)
    near_j = np.mod(np.floor(u).astype(np.int64), W)
    return val, ok & inside[near_i, near_j]


def evaluate(pred: np.ndarray, context: EventContext, mask: np.ndarray | None = None, *,
             transform: str = "sensor", register: str = "none", flow: str = "tensor",
             blur_sigma: float | None = None) -> dict[str, Any]:
    """All reference-free values of one reconstruction, with what they were computed on.

    Returns:
        ``{"e_align", "js_divergence", "js_chance", "e_pe" (None without pairs), "validity_fraction",
        "offset", "transform", "flow", "register", "blur_sigma"}``; ``validity_fraction`` is the
        w-weighted share of the event-side Omega0 that the method's mask keeps (report it beside the values).
    """
    Pn, En, om, w, details = _prepared(pred, context, mask, transform, flow, blur_sigma, register)
    out: dict[str, Any] = {"e_align": e_align_maps(Pn, En, w, om), "js_divergence": js_maps(Pn, En, w, om),
                           "js_chance": js_maps(np.zeros_like(En), En, w, om)}
    out["e_pe"] = (e_pe(pred, context, mask, transform=transform)
                   if context.pairs is not None and len(context.pairs) else None)
    out.update(details)
    return out


E_ALIGN = Metric(name="e_align", fn=e_align, higher_is_better=True, range=(-1.0, 1.0), kind="reference_free")
JS_DIVERGENCE = Metric(name="js_divergence", fn=js_divergence, higher_is_better=False, range=(0.0, 1.0),
                       kind="reference_free", unit="bit")
E_PE = Metric(name="e_pe", fn=e_pe, higher_is_better=True, range=(-1.0, 1.0), kind="reference_free")
