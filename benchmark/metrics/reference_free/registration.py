"""Registration of a prediction to the events (none, yaw, SO(3)) before it is scored."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from benchmark.metrics.reference_free.config import _GRAD_EPS, FLOWS, REGISTERS, TRANSFORMS, _check_choice
from benchmark.metrics.reference_free.density import (
    _coverage_blur,
    _density_from_grad,
    _event_side,
    _prepare,
    _Side,
    _valid,
)
from benchmark.metrics.reference_free.maps import e_align_maps, image_gradient, sensor_transform

if TYPE_CHECKING:
    from benchmark.metrics.reference_free.context import EventContext


# ----------------------------------------------------------------------------------------- registration
def _fourier_shift_u(I: np.ndarray, s: float) -> np.ndarray:
    """I shifted by s px towards +u (circularly, band-limited)."""
    if s == 0:
        return I.copy()
    W = I.shape[1]
    F = np.fft.rfft(I, axis=1)
    k = np.fft.rfftfreq(W)
    out = np.fft.irfft(F * np.exp(-2j * math.pi * k * s), n=W, axis=1)
    return out


def _shift_mask_u(m: np.ndarray, s: float) -> np.ndarray:
    lo = int(math.floor(s))
    out = np.roll(m, lo, axis=1)
    if s != lo:
        out &= np.roll(m, lo + 1, axis=1)
    return out


def _rotate_pano(I: np.ndarray, R0: np.ndarray, order: int) -> np.ndarray:
    """I'(d) = I(R0^T d): :func:`panoscan.geometry.rotate_pano` (spline resampling, wrapping in u)."""
    from panoscan.geometry import rotate_pano

    return rotate_pano(I, R0, order=order)


def _euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World-frame rotation: roll about z (forward), pitch about x, yaw about y (down), degrees."""
    def rot(axis: int, a: float) -> np.ndarray:
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        Rm = np.eye(3)
        Rm[i, i] = Rm[j, j] = c
        Rm[i, j], Rm[j, i] = -s, s
        return Rm

    return rot(1, yaw) @ rot(0, pitch) @ rot(2, roll)


def _prepared(pred: np.ndarray, context: EventContext, mask: np.ndarray | None, transform: str,
              flow: str, blur_sigma: float | None, register: str
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(P_n, E_n, Omega, w) on the evaluated rows, and the details, after optional registration."""
    _check_choice("transform", transform, TRANSFORMS)
    _check_choice("flow", flow, FLOWS)
    _check_choice("register", register, REGISTERS)
    I = _prepare(pred, context)
    valid = _valid(I, mask)
    I = np.where(np.isfinite(I), I, 0.5)
    sigma = context.config.blur_sigma if blur_sigma is None else float(blur_sigma)
    details: dict[str, Any] = {"transform": transform, "flow": flow, "register": register,
                               "blur_sigma": sigma}

    def from_grad(side: _Side, gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
        P = _density_from_grad(gu, gv, side.M, side.S, flow)
        return _coverage_blur(P * side.S, side.S, side.om1, sigma, side.den)

    def maps_for(Ix: np.ndarray, side: _Side) -> np.ndarray:
        return from_grad(side, *image_gradient(sensor_transform(Ix[side.rows], transform, context.sensor)))

    if register == "none":
        side = _event_side(context, valid, sigma)
        details["offset"] = None
        details["validity_fraction"] = _fraction(side.om0, context)
        return maps_for(I, side), side.En, side.om, side.w, details
    if register == "yaw":
        # The brightness gradients are shifted (Sobel wraps in u, so this equals the gradient of the
        # shifted brightness); the evaluation set is the intersection over all shifts.
        shifts = np.arange(-16, 17) * 0.25
        common = valid.copy()
        for s in shifts:
            common &= _shift_mask_u(valid, s)
        side = _event_side(context, common, sigma)
        gu, gv = image_gradient(sensor_transform(I[side.rows], transform, context.sensor))
        Fu, Fv = np.fft.rfft(gu, axis=1), np.fft.rfft(gv, axis=1)
        k = np.fft.rfftfreq(context.W)
        best: tuple[float, float, np.ndarray | None] = (-2.0, 0.0, None)
        for s in shifts:
            ph = np.exp(-2j * math.pi * k * s)
            gus = np.fft.irfft(Fu * ph, n=context.W, axis=1)
            gvs = np.fft.irfft(Fv * ph, n=context.W, axis=1)
            small = gus * gus + gvs * gvs < _GRAD_EPS ** 2
            gus[small] = 0.0
            gvs[small] = 0.0
            Pn = from_grad(side, gus, gvs)
            val = e_align_maps(Pn, side.En, side.w, side.om)
            if val > best[0]:
                best = (val, float(s), Pn)
        details["offset"] = {"u_px": best[1], "yaw_deg": best[1] * 360.0 / context.W}
        details["validity_fraction"] = _fraction(side.om0, context)
        return best[2], side.En, side.om, side.w, details  # type: ignore[return-value]
    # so3: coordinate ascent over (yaw, pitch, roll) on a 0.25 deg grid within +-2 deg
    grid = np.arange(-8, 9) * 0.25
    ang = [0.0, 0.0, 0.0]
    vm = valid.astype(np.float64)
    common = valid.copy()
    for a in (-2.0, 2.0):
        for axis in range(3):
            e = [0.0, 0.0, 0.0]
            e[axis] = a
            common &= _rotate_pano(vm, _euler(*e), 0) > 0.5
    side = _event_side(context, common, sigma)
    cache: dict[tuple[float, ...], tuple[float, np.ndarray]] = {}

    def score(a: tuple[float, ...]) -> float:
        if a not in cache:
            Ix = I if a == (0.0, 0.0, 0.0) else _rotate_pano(I, _euler(*a), 3)
            Pn = maps_for(Ix, side)
            cache[a] = (e_align_maps(Pn, side.En, side.w, side.om), Pn)
        return cache[a][0]

    for _ in range(2):
        for axis in range(3):
            cands = []
            for g in grid:
                a = list(ang)
                a[axis] = float(g)
                cands.append((score(tuple(a)), float(g)))
            ang[axis] = max(cands)[1]
    key = tuple(ang)
    score(key)
    details["offset"] = {"yaw_deg": ang[0], "pitch_deg": ang[1], "roll_deg": ang[2]}
    details["validity_fraction"] = _fraction(side.om0, context)
    return cache[key][1], side.En, side.om, side.w, details


def _fraction(om0: np.ndarray, context: EventContext) -> float:
    base = context.omega0
    n = float((context.w * base).sum())
    return float((context.w * (om0 & base)).sum() / n) if n > 0 else 0.0
