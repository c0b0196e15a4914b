"""Per-method maps: the predicted and observed event densities and the masks they are compared in."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from benchmark.metrics.reference_free.config import FLOWS, _check_choice
from benchmark.metrics.reference_free.maps import (
    as_luma,
    erode,
    gaussian_blur,
    image_gradient,
    sensor_transform,
)
from panoscan.errors import PanoScanError

if TYPE_CHECKING:
    from benchmark.metrics.reference_free.context import EventContext


# --------------------------------------------------------------------------------------- per method maps
def masks_for(context: EventContext, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Omega0, Omega1, Omega) of the context with an optional method validity mask (H x W, truthy = valid)."""
    S = context.S
    pos = S[S > 0]
    thr = context.config.coverage_fraction * float(np.median(pos)) if pos.size else 0.0
    om0 = (S > thr) & (S > 0) & context.coverage
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != S.shape:
            raise PanoScanError(f"validity mask must have shape {S.shape}, got {m.shape}")
        om0 &= m.astype(bool)
    om1 = erode(om0, 1)
    return om0, om1, erode(om1, 2)


def _coverage_blur(X: np.ndarray, S: np.ndarray, omega1: np.ndarray, sigma: float,
                   den: np.ndarray | None = None) -> np.ndarray:
    """G*(X 1_Omega1) / G*(S 1_Omega1), 0 where the denominator vanishes (``den``: that denominator)."""
    if X.size == 0:
        return np.zeros_like(X, dtype=np.float64)
    if den is None:
        den = _coverage_den(S, omega1, sigma)
    num = gaussian_blur(np.where(omega1, X, 0.0), sigma)
    out = np.zeros_like(num)
    ok = den > 0
    out[ok] = num[ok] / den[ok]
    return out


def _coverage_den(S: np.ndarray, omega1: np.ndarray, sigma: float) -> np.ndarray:
    """G*(S 1_Omega1), with values below 1e-12 of its maximum set to 0."""
    if S.size == 0:
        return np.zeros_like(S, dtype=np.float64)
    den = gaussian_blur(np.where(omega1, S, 0.0), sigma)
    den[den <= 1e-12 * max(float(den.max()), 1e-300)] = 0.0
    return den


def observed_density(context: EventContext, omega1: np.ndarray | None = None,
                     blur_sigma: float | None = None) -> np.ndarray:
    """E_n = G*(E 1_Omega1) / G*(S 1_Omega1) (events per unit coverage)."""
    om1 = context.omega1 if omega1 is None else np.asarray(omega1, dtype=bool)
    sigma = context.config.blur_sigma if blur_sigma is None else float(blur_sigma)
    return _coverage_blur(context.E, context.S, om1, sigma)


def _density_from_grad(gu: np.ndarray, gv: np.ndarray, M: np.ndarray, S: np.ndarray, flow: str) -> np.ndarray:
    """P = sqrt(g^T M g / S) (``"tensor"``) or |g| (``"isotropic"``); 0 where S = 0."""
    if flow == "isotropic":
        return np.sqrt(gu * gu + gv * gv)
    q = gu * gu * M[..., 0, 0] + 2.0 * gu * gv * M[..., 0, 1] + gv * gv * M[..., 1, 1]
    out = np.zeros_like(q)
    ok = S > 0
    out[ok] = np.sqrt(np.maximum(q[ok], 0.0) / S[ok])
    return out


@dataclass(frozen=True, eq=False)
class _Side:
    """The event side for one validity mask, cropped to the rows that hold Omega0 (plus one)."""

    om0: np.ndarray  # full size
    rows: slice
    om1: np.ndarray
    om: np.ndarray
    En: np.ndarray
    den: np.ndarray
    S: np.ndarray
    M: np.ndarray
    w: np.ndarray


def _event_side(context: EventContext, valid: np.ndarray | None, sigma: float) -> _Side:
    """Masks, E_n and the blur denominator for a validity mask, memoised per context.

    The metrics of one reconstruction share them; the context is treated as immutable. Cropping to the
    rows of Omega0 is exact: everything outside Omega1 is zeroed before blurring, and the gradient stencil
    of Omega1 stays inside Omega0.
    """
    key = (float(sigma), None if valid is None else
           hashlib.blake2b(np.packbits(np.asarray(valid, dtype=bool)).tobytes(), digest_size=16).hexdigest())
    memo = context.__dict__.setdefault("_memo", {})
    if key not in memo:
        om0, om1, om = masks_for(context, valid)
        r = np.flatnonzero(om0.any(axis=1))
        rows = slice(max(int(r[0]) - 1, 0), min(int(r[-1]) + 2, context.H)) if r.size else slice(0, 0)
        S = context.S[rows]
        om1c = om1[rows]
        den = _coverage_den(S, om1c, sigma)
        En = _coverage_blur(context.E[rows], S, om1c, sigma, den)
        if len(memo) >= 4:
            memo.pop(next(iter(memo)))
        memo[key] = _Side(om0=om0, rows=rows, om1=om1c, om=om[rows], En=En, den=den, S=S,
                          M=context.M[rows], w=context.w[rows])
    return memo[key]


def predicted_density(I: np.ndarray, context: EventContext, transform: str = "sensor", *,
                      mask: np.ndarray | None = None, flow: str = "tensor", blur_sigma: float | None = None,
                      omega1: np.ndarray | None = None) -> np.ndarray:
    """P_n of a reconstruction: ``sqrt(g^T M g / S)`` of ``L = T(I)``, coverage-blurred like E_n.

    Args:
        I: H x W (or H x W x 3) reconstruction in [0, 1].
        context: the scene's :class:`EventContext`.
        transform: ``"sensor"``, ``"linear"`` or ``"log"``.
        mask: method validity mask (used to build Omega1 when ``omega1`` is not given).
        flow: ``"tensor"`` (project gradients on the motion) or ``"isotropic"`` (|g|).
        blur_sigma: None uses the context's.
        omega1: the blur support; None derives it from ``mask``.
    """
    _check_choice("flow", flow, FLOWS)
    L = sensor_transform(_prepare(I, context), transform, context.sensor)
    if omega1 is None:
        omega1 = masks_for(context, mask)[1]
    sigma = context.config.blur_sigma if blur_sigma is None else float(blur_sigma)
    gu, gv = image_gradient(np.nan_to_num(L, nan=0.0))
    P = _density_from_grad(gu, gv, context.M, context.S, flow)
    return _coverage_blur(P * context.S, context.S, np.asarray(omega1, dtype=bool), sigma)


def _prepare(pred: np.ndarray, context: EventContext) -> np.ndarray:
    I = as_luma(pred)
    if I.shape != (context.H, context.W):
        raise PanoScanError(f"reconstruction shape {I.shape} does not match the event context "
                            f"{(context.H, context.W)}")
    return I


def _valid(pred: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    I = as_luma(pred)
    valid = np.isfinite(I)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != I.shape:
            raise PanoScanError(f"validity mask must have shape {I.shape}, got {m.shape}")
        valid &= m.astype(bool)
    return valid
