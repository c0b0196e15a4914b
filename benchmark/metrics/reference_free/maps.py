"""Pure map functions of the reference-free metrics: weights, transforms, gradients, blurs, the map scores."""

from __future__ import annotations

import math

import numpy as np

from benchmark.metrics.reference_free.config import _GRAD_EPS, TRANSFORMS, SensorTransform, _check_choice
from panoscan.errors import PanoScanError


# ----------------------------------------------------------------------------------- pure map functions
def pixel_weights(H: int, W: int) -> np.ndarray:
    """``cos(theta)`` of every pixel centre (H x W float64), the spherical area weight (WS-PSNR)."""
    theta = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    return np.broadcast_to(np.cos(theta)[:, None], (H, W)).copy()


def _srgb_eotf(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1]."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _srgb_oetf(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of values in [0, 1]."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def as_luma(pred: np.ndarray) -> np.ndarray:
    """H x W luma (float64) of an H x W or H x W x 3 sRGB-encoded image in [0, 1] (Rec.709 luminance).

    Raises:
        PanoScanError: any other shape.
    """
    a = np.asarray(pred, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 3:
        lin = _srgb_eotf(np.clip(a, 0.0, 1.0))
        a = _srgb_oetf(lin @ np.array([0.2126, 0.7152, 0.0722]))
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise PanoScanError(f"reconstruction must be H x W or H x W x 3, got shape {a.shape}")
    return a


def sensor_transform(I: np.ndarray, transform: str = "sensor", sensor: SensorTransform | None = None
                     ) -> np.ndarray:
    """The brightness L = T(I) whose gradients predict events (see the module docstring).

    Args:
        I: H x W luma in [0, 1] (display-referred, sRGB-encoded as the ground truth).
        transform: ``"sensor"``, ``"linear"`` or ``"log"``.
        sensor: lin-log parameters for ``"sensor"`` and the ``"log"`` offset.
    """
    _check_choice("transform", transform, TRANSFORMS)
    sensor = sensor or SensorTransform()
    I = np.asarray(I, dtype=np.float64)
    if transform == "linear":
        return I.copy()
    if transform == "log":
        return np.log(np.clip(I, 0.0, None) + sensor.log_eps)
    x = sensor.dn_white * _srgb_eotf(np.clip(I, 0.0, 1.0))
    k = sensor.lin_log_threshold
    if k <= 0:
        return np.log(np.maximum(x, 1e-6))
    above = np.log(np.maximum(x, k))
    below = x * (math.log(k) / k) if sensor.form == "chord" else math.log(k) + (x - k) / k
    return np.where(x >= k, above, below)


def image_gradient(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dL/du, dL/dv) by Sobel / 8, wrapping in u (columns), replicating rows; |g| < 1e-9 set to 0."""
    L = np.asarray(L, dtype=np.float64)
    P = np.pad(L, ((1, 1), (0, 0)), mode="edge")
    P = np.concatenate([P[:, -1:], P, P[:, :1]], axis=1)  # wrap one column each side
    dx = P[:, 2:] - P[:, :-2]  # L[., j+1] - L[., j-1]
    gu = dx[:-2] + dx[2:]
    gu += 2.0 * dx[1:-1]
    gu *= 0.125
    sm = P[:, :-2] + P[:, 2:]
    sm += 2.0 * P[:, 1:-1]
    gv = sm[2:] - sm[:-2]
    gv *= 0.125
    small = gu * gu + gv * gv < _GRAD_EPS ** 2
    gu[small] = 0.0
    gv[small] = 0.0
    return gu, gv


def gaussian_blur(X: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian filter wrapping in u and zero-padded in v (truncated at 4 sigma); sigma 0 copies."""
    X = np.asarray(X, dtype=np.float64)
    if sigma <= 0:
        return X.copy()
    from scipy.ndimage import gaussian_filter1d

    Y = gaussian_filter1d(X, sigma, axis=1, mode="wrap", truncate=4.0)
    return gaussian_filter1d(Y, sigma, axis=0, mode="constant", cval=0.0, truncate=4.0)


def erode(mask: np.ndarray, r: int) -> np.ndarray:
    """Erosion by a (2r + 1)^2 square, wrapping in u, treating rows outside the map as empty."""
    m = np.asarray(mask, dtype=bool)
    if r <= 0:
        return m.copy()
    out = m.copy()
    for s in range(1, r + 1):
        out &= np.roll(m, s, axis=1) & np.roll(m, -s, axis=1)
    col = out
    out = col.copy()
    for s in range(1, r + 1):
        out[s:] &= col[:-s]
        out[:-s] &= col[s:]
        out[:s] = False
        out[-s:] = False
    return out


def _check_maps(*maps: np.ndarray) -> tuple[np.ndarray, ...]:
    arrs = tuple(np.asarray(m, dtype=np.float64) for m in maps[:-1]) + (np.asarray(maps[-1], dtype=bool),)
    shape = arrs[0].shape
    for a in arrs[1:]:
        if a.shape != shape:
            raise PanoScanError(f"maps differ in shape: {shape} vs {a.shape}")
    return arrs


def e_align_maps(P_n: np.ndarray, E_n: np.ndarray, w: np.ndarray, omega_mask: np.ndarray) -> float:
    """w-weighted Pearson correlation of P_n and E_n over ``omega_mask`` (0 when either is constant).

    Raises:
        PanoScanError: shapes differ, the mask is empty, or a value inside it is not finite.
    """
    P_n, E_n, w, m = _check_maps(P_n, E_n, w, omega_mask)
    if not m.any():
        raise PanoScanError("E-Align: the evaluation mask is empty")
    p, e, ww = P_n[m], E_n[m], w[m]
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(e)) and np.all(np.isfinite(ww))):
        raise PanoScanError("E-Align: non-finite values inside the evaluation mask")
    sw = ww.sum()
    if sw <= 0:
        raise PanoScanError("E-Align: the weights sum to zero on the evaluation mask")
    dp = p - (ww * p).sum() / sw
    de = e - (ww * e).sum() / sw
    vp = (ww * dp * dp).sum()
    ve = (ww * de * de).sum()
    if vp <= 1e-300 * sw or ve <= 1e-300 * sw:
        return 0.0
    return float(np.clip((ww * dp * de).sum() / math.sqrt(vp * ve), -1.0, 1.0))


def js_bits(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence (base 2, in [0, 1]) of two discrete distributions (normalised here)."""
    p = np.asarray(p, dtype=np.float64).ravel()
    q = np.asarray(q, dtype=np.float64).ravel()
    if p.shape != q.shape:
        raise PanoScanError(f"JS: distributions differ in length: {p.size} vs {q.size}")
    if np.any(p < 0) or np.any(q < 0) or p.sum() <= 0 or q.sum() <= 0:
        raise PanoScanError("JS: distributions must be non-negative with a positive sum")
    p = p / p.sum()
    q = q / q.sum()
    mix = 0.5 * (p + q)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(p > 0, p * np.log2(p / mix), 0.0).sum()
        b = np.where(q > 0, q * np.log2(q / mix), 0.0).sum()
    return float(np.clip(0.5 * (a + b), 0.0, 1.0))


def _js_inputs(P_n: np.ndarray, E_n: np.ndarray, w: np.ndarray, omega_mask: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    P_n, E_n, w, m = _check_maps(P_n, E_n, w, omega_mask)
    if not m.any():
        raise PanoScanError("JS: the evaluation mask is empty")
    p, e, ww = P_n[m], E_n[m], w[m]
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(e))):
        raise PanoScanError("JS: non-finite values inside the evaluation mask")
    scale = max(np.abs(p).max(), np.abs(e).max(), 1e-300)
    if p.min() < -1e-12 * scale or e.min() < -1e-12 * scale or ww.min() < 0:
        raise PanoScanError("JS: densities and weights must be non-negative")
    return np.clip(p, 0, None), np.clip(e, 0, None), ww


def _as_distribution(x: np.ndarray, ww: np.ndarray) -> np.ndarray:
    d = ww * x
    s = d.sum()
    return d / s if s > 0 else ww / ww.sum()


def js_maps(P_n: np.ndarray, E_n: np.ndarray, w: np.ndarray, omega_mask: np.ndarray) -> float:
    """JS divergence (bits) of w P_n and w E_n as spatial distributions over ``omega_mask``.

    A map summing to 0 on the mask becomes the weight distribution w / sum w (so a constant image gives the
    chance level exactly).
    """
    p, e, ww = _js_inputs(P_n, E_n, w, omega_mask)
    return js_bits(_as_distribution(p, ww), _as_distribution(e, ww))


def _js_histogram(P_n: np.ndarray, E_n: np.ndarray, w: np.ndarray, omega_mask: np.ndarray,
                  bins: int = 64) -> float:
    """The rejected "paper-literal" reading: JS of 64-bin value histograms (each map / its 99th percentile)."""
    p, e, _ = _js_inputs(P_n, E_n, w, omega_mask)
    hists = []
    for x in (p, e):
        s = np.percentile(x, 99)
        y = np.clip(x / s, 0, 1) if s > 0 else np.zeros_like(x)
        hists.append(np.histogram(y, bins=bins, range=(0.0, 1.0))[0].astype(np.float64))
    return js_bits(hists[0], hists[1])
