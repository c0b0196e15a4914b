"""Reference-free metrics for panoramas reconstructed from events: E-Align, JS divergence, E-PE.

The E2Pano paper names "JS Div." and "E-Align" but defines neither; these definitions follow
``shared/REFERENCE-FREE-METRICS.md`` (derived from the event-generation model used by EMBA, EPBA, EKLT and
CMax-SLAM, and the map-comparison metrics of saliency evaluation). Notation (docs/FORMAT.md conventions, H x W
equirectangular panorama, u = column, v = row, latitude theta positive down):

Event side, once per scene and reference trajectory (:class:`EventContext`, cacheable to ``.npz``):

* ``E``: every event's sensor-pixel bearing mapped with R(t) (slerp, one R per batch of 100 events at the
  batch's mid time; ``panoscan.geometry.events_to_directions``) onto the panorama, a bilinear unsigned vote
  of 1 at (u - 0.5, v - 0.5), wrapping in u, taps outside the rows dropped (equal to
  ``panoscan.geometry.event_map``). Optional hot-pixel filter: drop sensor pixels whose event count exceeds
  Q3 + 10 IQR of the per-pixel counts (recorded in ``info``).
* Motion tensor ``M`` (H x W x 2 x 2) and coverage ``S``: over time steps in which the fastest footprint
  pixel moves at most ``max_step_px`` panorama pixels (and which last at most ``max_step_s``), with the
  rotation at the step's mid time and the step's mean world-frame angular velocity omega, for every
  panorama pixel m of the footprint's bounding box with camera z > 0 and the (distorted) projection inside
  the sensor: r_dot = omega x d(m), v = (u_dot, v_dot) =
  ((W / 2 pi)(d_z r_x - d_x r_z) / (d_x^2 + d_z^2), (H / pi) r_y / cos theta),
  rho = fx fy / z_c^3 (2 pi / W)(pi / H) cos(theta) sensor pixels per panorama pixel, and
  ``M += f rho dt v v^T / |v|``, ``S += f rho |v| dt`` (S = trace M). ``f`` in [0, 1] is the fraction of the
  step the pixel spends inside the sensor (its distance to the sensor border over its sensor-plane motion
  in the step), so entries and exits are integrated within a step: S is within 0.1 % of the closed form
  for 2-px steps, where whole-step sums are off by up to 2.5 % pixel to pixel. Expected events per
  panorama pixel are ``sum rho |grad L . v| dt / C``, so ``E / S`` is the observed per-pass event density.
* Masks: ``Omega0 = (S > 0.05 median(S > 0)) & coverage & validity`` (coverage = the scene's ``gt_mask``,
  else S > 0; validity = the method's mask and its finite pixels), ``Omega1 = erode(Omega0, 1 px)`` (the
  gradient stencil), ``Omega = erode(Omega1, 2 px)`` (the blur support; the evaluation set). Erosions use a
  square element and wrap in u. Weights ``w = cos(theta)`` (as WS-PSNR).
* ``blur`` is a Gaussian convolution (sigma 1 px, truncated at 4 sigma, wrapping in u) normalised over
  Omega1 by the coverage: ``E_n = G*(E 1_Omega1) / G*(S 1_Omega1)``.

Reconstruction side (:func:`predicted_density`): ``L = T(I)`` with ``T = "sensor"`` (default): ``X = s
sRGB_EOTF(clip(I, 0, 1))`` and the lin-log of the events' simulator (:class:`SensorTransform`: v2e's chord
below the knee by default, the PanoScan simulator's tangent for generated scenes, whose parameters are read
from the scene attributes), ``"linear"`` (L = I) or ``"log"`` (``log(I + 0.01)``, EKLT). ``g = (dL/du,
dL/dv)`` by Sobel / 8, wrapping in u, replicating rows; |g| < 1e-9 is set to 0. ``P = sqrt(g^T M g / S)``
(``flow="tensor"``: for single-axis motion exactly the coverage-weighted mean of |g . v_hat|) or ``|g|``
(``"isotropic"``), and ``P_n = G*(P S 1_Omega1) / G*(S 1_Omega1)``: the predicted counts P S blurred and
divided by the same blurred coverage as ``E_n``, so that for single-axis motion ``E[E_n] = P_n / C`` up
to the bilinear vote. (This is our reading of the spec's "the same blur"; a plain normalised blur of P
gives the same values to 0.001 on the test scan.)

Metrics on Omega with weights w:

* **E-Align** (higher is better, [-1, 1]): the w-weighted Pearson correlation of P_n and E_n; 0 when
  var(P_n) = 0 (a constant image). Invariant to L -> aL + b (a > 0), to the contrast threshold and to
  scaling E; unsigned, so under ``T = "linear"`` blind to a contrast inversion.
* **JS divergence** (lower is better, [0, 1] bits): p = w P_n / sum w P_n (w / sum w if that sum is 0),
  q = w E_n / sum w E_n; ``JS = 1/2 sum p log2(p / mix) + 1/2 sum q log2(q / mix)``, mix = (p + q) / 2,
  0 log 0 = 0. Its chance level ``JS_0 = JS(w / sum w, q)`` (what a constant image gets) depends on the
  scene's event noise and is reported beside it (:func:`js_chance_level`, ``evaluate()["js_chance"]``).
  ``mode="histogram"`` is the rejected "paper-literal" reading (64-bin histograms of P_n and E_n, each
  divided by its 99th percentile): blind to geometry, kept only as an option.
* **E-PE** (secondary, [-1, 1], not registered): EPBA's residual without C in EKLT's cosine form over
  consecutive events of a sensor pixel (same-timestamp events merged, polarity sum o_j; an even subsample of
  at most ``max_pairs`` pairs is kept in the context): c_j = L(m_j) - L(m_{j-1}) (bilinear, wrap in u),
  pairs with |dp| > 10 px or < 1e-6 px or an end outside Omega0 dropped,
  ``E-PE = sum o c / sqrt(sum o^2 sum c^2)``. Signed and very sensitive to the trajectory: a
  self-consistency number.

Registration (``register="yaw"``): the reconstruction's brightness is shifted circularly in u (Fourier
shift of its gradients, no interpolation blur) by -4..4 px in 0.25 px steps and the shift maximising
E-Align is kept (JS is evaluated at that shift); the evaluation set is the intersection over all shifts.
``"so3"``: coordinate ascent (two rounds) over yaw / pitch / roll offsets of -2..2 degrees in 0.25 degree
steps (cubic-spline resampling; slow). :func:`evaluate` returns the offset.

Values are comparable across methods on one scene, not across scenes (noise, coverage and texture change
the attainable maximum and JS_0); report the validity fraction beside them (``evaluate``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.metrics.base import Metric
from panoscan.errors import FormatError, PanoScanError, unknown_name

__all__ = [
    "TRANSFORMS", "REGISTERS", "FLOWS", "LIN_LOG_FORMS", "SensorTransform", "ContextConfig", "EventContext",
    "sensor_transform", "image_gradient", "gaussian_blur", "erode", "pixel_weights",
    "e_align_maps", "js_maps", "js_bits", "predicted_density", "observed_density", "masks_for",
    "e_align", "js_divergence", "js_chance_level", "e_pe", "evaluate",
    "E_ALIGN", "JS_DIVERGENCE", "E_PE",
]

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


# ------------------------------------------------------------------------------------------ event side
@dataclass(eq=False)
class EventContext:
    """Event-side inputs of one scene on an H x W panorama, built once and shared by every method.

    Attributes:
        H, W: panorama shape.
        E: H x W bilinear unsigned event votes.
        M: H x W x 2 x 2 motion tensor (order u, v), ``sum rho dt v v^T / |v|``.
        S: H x W coverage ``sum rho |v| dt`` (= trace M).
        coverage: H x W bool scene coverage mask (the scene's ``gt_mask``, else ``S > 0``).
        omega0, omega1, omega: event-side masks without a method mask (see the module docstring).
        w: H x W weights cos(theta).
        E_n: observed per-pass density on ``omega`` (no method mask).
        sensor: the lin-log parameters of the ``"sensor"`` transform.
        config: how the context was built.
        pairs: E-PE event pairs, ``(N, 5)`` float32 (u0, v0, u1, v1, o), or None.
        info: JSON-able facts (event counts, hot pixels, time range, steps, timings, key).
    """

    H: int
    W: int
    E: np.ndarray
    M: np.ndarray
    S: np.ndarray
    coverage: np.ndarray
    sensor: SensorTransform = field(default_factory=SensorTransform)
    config: ContextConfig = field(default_factory=ContextConfig)
    pairs: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    omega0: np.ndarray = field(init=False, repr=False)
    omega1: np.ndarray = field(init=False, repr=False)
    omega: np.ndarray = field(init=False, repr=False)
    w: np.ndarray = field(init=False, repr=False)
    E_n: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        H, W = int(self.H), int(self.W)
        self.H, self.W = H, W
        for name, shape in (("E", (H, W)), ("S", (H, W)), ("coverage", (H, W)), ("M", (H, W, 2, 2))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise PanoScanError(f"EventContext.{name} must have shape {shape}, got {a.shape}")
        self.E = np.asarray(self.E, dtype=np.float64)
        self.S = np.asarray(self.S, dtype=np.float64)
        self.M = np.asarray(self.M, dtype=np.float64)
        self.coverage = np.asarray(self.coverage).astype(bool)
        self.w = pixel_weights(H, W)
        self.omega0, self.omega1, self.omega = masks_for(self, None)
        self.E_n = observed_density(self, self.omega1)

    def __repr__(self) -> str:
        n = self.info.get("num_events")
        return (f"EventContext({self.H}x{self.W}, events={n}, evaluated px={int(self.omega.sum())}, "
                f"sensor={self.sensor})")

    # ---- construction
    @classmethod
    def from_arrays(cls, events: np.ndarray | Iterable[np.ndarray], camera: Any, traj_t_us: np.ndarray,
                    traj_q: np.ndarray, H: int, W: int, coverage_mask: np.ndarray | None = None, *,
                    sensor: SensorTransform | None = None, config: ContextConfig | None = None,
                    t_range_us: tuple[int, int] | None = None, progress: bool = False) -> EventContext:
        """Build the context from events (an array, or an iterable of sorted chunks) and a trajectory.

        Args:
            events: EVENT_DTYPE array or an iterable of chunks (a re-iterable one, e.g. a list, is needed
                when the hot-pixel filter is on: it reads the events twice).
            camera: a :class:`panoscan.geometry.Camera`.
            traj_t_us: [N] reference trajectory times (us).
            traj_q: [N, 4] its camera-to-world quaternions.
            H: panorama rows.
            W: panorama columns (2 H).
            coverage_mask: the scene's coverage (``gt_mask``); None uses S > 0.
            sensor: lin-log parameters (defaults: 255 DN at white, knee 20 DN).
            config: build options.
            t_range_us: the scan's time range for M and S; None uses the first and last event.
            progress: show a tqdm bar over event chunks.
        """
        return _build_context(events, camera, traj_t_us, traj_q, H, W, coverage_mask, sensor=sensor,
                              config=config, t_range_us=t_range_us, progress=progress)

    @classmethod
    def from_scene(cls, scene: Any, H: int | None = None, W: int | None = None, *,
                   sensor: SensorTransform | None = None, config: ContextConfig | None = None,
                   cache: str | Path | None = None, progress: bool = False) -> EventContext:
        """Build (or load from ``cache``) the context of a scene file.

        Args:
            scene: a :class:`panoscan.format.Scene`, or the path of a scene file.
            H: panorama rows; None (with W None) uses the scene's ground-truth shape.
            W: panorama columns.
            sensor: lin-log parameters; None reads them from the scene's simulator attributes.
            config: build options.
            cache: an ``.npz`` path: loaded when its key (scene file, size, mtime, event count, shape,
                config, sensor, version) matches, else built and written there.
            progress: show a tqdm bar.
        """
        opened = None
        if isinstance(scene, (str, Path)):
            from panoscan.format import Scene

            opened = scene = Scene(scene)
        try:
            if H is None or W is None:
                shape = getattr(scene, "pano_shape", None)
                if shape is None:
                    raise PanoScanError(f"{getattr(scene, 'path', scene)}: no ground-truth panorama to take "
                                        "the panorama shape from; pass H and W")
                H, W = (int(x) for x in shape)
            H, W = int(H), int(W)
            sensor = sensor or SensorTransform.from_attrs(getattr(scene, "attrs", None))
            config = config or ContextConfig()
            key = _scene_key(scene, H, W, sensor, config)
            if cache is not None and Path(cache).is_file():
                try:
                    ctx = cls.load(cache)
                    if ctx.info.get("key") == key:
                        return ctx
                except (FormatError, OSError, KeyError, ValueError):
                    pass
            t_us, q = scene.trajectory
            cov = None
            try:
                gm = scene.gt_mask
                if gm is not None and np.asarray(gm).shape == (H, W):
                    cov = np.asarray(gm) > 0
            except (AttributeError, KeyError, PanoScanError):
                cov = None
            chunk = max(config.batch, config.chunk - config.chunk % config.batch)
            tr = getattr(scene, "t_range_us", None)
            ctx = _build_context(_ReIter(lambda: scene.iter_events(chunk=chunk)), scene.camera, t_us, q, H, W,
                                 cov, sensor=sensor, config=config,
                                 t_range_us=tuple(int(x) for x in tr) if tr is not None else None,
                                 progress=progress, num_events=getattr(scene, "num_events", None))
            ctx.info["key"] = key
            ctx.info["scene_id"] = str(getattr(scene, "attrs", {}).get("scene_id", ""))
            if cache is not None:
                ctx.save(cache)
            return ctx
        finally:
            if opened is not None and hasattr(opened, "close"):
                opened.close()

    # ---- persistence
    def save(self, path: str | Path) -> Path:
        """Write the context to an ``.npz`` (atomically: a temporary name, then renamed)."""
        import os

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"version": CONTEXT_VERSION, "H": self.H, "W": self.W,
                "sensor": dataclasses.asdict(self.sensor), "config": dataclasses.asdict(self.config),
                "info": self.info}
        arrays: dict[str, np.ndarray] = {"E": self.E, "M": self.M, "S": self.S, "coverage": self.coverage}
        if self.pairs is not None:
            arrays["pairs"] = self.pairs
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta, default=_json_default)), **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> EventContext:
        """Read a context written by :meth:`save`.

        Raises:
            FormatError: the file is not such a context or has another version.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("version") != CONTEXT_VERSION:
                    raise FormatError(f"{path}: event context version {meta.get('version')!r}, "
                                      f"expected {CONTEXT_VERSION}")
                arrays = {k: z[k] for k in ("E", "M", "S", "coverage")}
                pairs = z["pairs"] if "pairs" in z.files else None
        except (OSError, ValueError, KeyError) as exc:
            raise FormatError(f"{path}: not an event context file ({exc})") from exc
        return cls(H=meta["H"], W=meta["W"], sensor=SensorTransform(**meta["sensor"]),
                   config=ContextConfig(**meta["config"]), pairs=pairs, info=meta["info"], **arrays)

    # ---- derived values
    def chance_level(self, mask: np.ndarray | None = None) -> float:
        """JS_0 on the masks of ``mask`` (see :func:`js_chance_level`)."""
        return js_chance_level(self, mask)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class _ReIter:
    """An iterable that calls a factory on each iteration (so events can be read twice)."""

    def __init__(self, factory: Any) -> None:
        self.factory = factory

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.factory())


def _scene_key(scene: Any, H: int, W: int, sensor: SensorTransform, config: ContextConfig) -> str:
    path = getattr(scene, "path", None)
    stat: list[Any] = []
    if path is not None and Path(path).is_file():
        st = Path(path).stat()
        stat = [Path(path).name, st.st_size, st.st_mtime_ns]
    blob = json.dumps([CONTEXT_VERSION, stat, int(getattr(scene, "num_events", -1)), H, W,
                       dataclasses.asdict(sensor), dataclasses.asdict(config),
                       str(getattr(scene, "attrs", {}).get("scene_id", ""))], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _iter_chunks(events: np.ndarray | Iterable[np.ndarray], chunk: int) -> Iterator[np.ndarray]:
    if isinstance(events, np.ndarray):
        for i in range(0, len(events), chunk):
            yield events[i:i + chunk]
    else:
        for ev in events:
            ev = np.asarray(ev)
            for i in range(0, len(ev), chunk):
                yield ev[i:i + chunk]


def _check_event_chunk(ev: np.ndarray, w: int, h: int) -> None:
    if ev.dtype.names is None or not {"x", "y", "t", "p"} <= set(ev.dtype.names):
        raise PanoScanError(f"events must be a structured array with fields x, y, t, p, got {ev.dtype}")
    if len(ev) and (int(ev["x"].max()) >= w or int(ev["y"].max()) >= h):
        raise PanoScanError(f"event coordinates outside the {w} x {h} sensor "
                            f"(max x {int(ev['x'].max())}, max y {int(ev['y'].max())})")


def _hot_pixels(events: Any, w: int, h: int, chunk: int, k: float) -> tuple[np.ndarray, dict[str, Any]]:
    counts = np.zeros(w * h, dtype=np.int64)
    for ev in _iter_chunks(events, chunk):
        _check_event_chunk(ev, w, h)
        counts += np.bincount(ev["y"].astype(np.int64) * w + ev["x"], minlength=w * h)
    q1, q3 = np.percentile(counts, [25, 75])
    limit = q3 + k * (q3 - q1)
    hot = counts > limit
    keep = (~hot).reshape(h, w).astype(np.uint8)
    idx = np.flatnonzero(hot)
    info = {"hot_pixel_limit": float(limit), "hot_pixels": int(hot.sum()),
            "hot_pixel_events": int(counts[hot].sum()),
            "hot_pixel_xy": [[int(i % w), int(i // w)] for i in idx[:1000]]}
    return keep, info


def _build_context(events: Any, camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int,
                   coverage_mask: np.ndarray | None, *, sensor: SensorTransform | None,
                   config: ContextConfig | None, t_range_us: tuple[int, int] | None,
                   progress: bool, num_events: int | None = None) -> EventContext:
    from benchmark.metrics import _rf_kernels as K
    from panoscan.geometry import events_to_directions

    H, W = int(H), int(W)
    if H < 4 or W != 2 * H:
        raise PanoScanError(f"panorama shape must be H x 2H with H >= 4, got {H} x {W}")
    config = config or ContextConfig()
    sensor = sensor or SensorTransform()
    traj_t_us = np.asarray(traj_t_us, dtype=np.int64)
    traj_q = np.asarray(traj_q, dtype=np.float64)
    if traj_t_us.ndim != 1 or traj_q.shape != (traj_t_us.shape[0], 4) or traj_t_us.shape[0] < 2:
        raise PanoScanError(f"trajectory needs t [N >= 2] and q [N, 4], got {traj_t_us.shape} and "
                            f"{traj_q.shape}")
    w, h = int(camera.width), int(camera.height)
    info: dict[str, Any] = {"H": H, "W": W, "camera": [w, h]}
    t_start = time.perf_counter()
    keep = np.ones((h, w), dtype=np.uint8)
    if config.hot_pixel_filter:
        keep, hot = _hot_pixels(events, w, h, config.chunk, config.hot_pixel_iqr)
        info.update(hot)
    E = np.zeros((H, W))
    pair_every = 0
    cap = 0
    total = 0
    if config.max_pairs > 0:
        # Candidate pairs < events: keep every k-th so that about max_pairs survive (the first max_pairs
        # when the count is unknown).
        if isinstance(events, np.ndarray):
            n_est = len(events)
        elif isinstance(events, (list, tuple)):
            n_est = sum(len(e) for e in events)
        else:
            n_est = num_events
        cap = config.max_pairs
        pair_every = max(1, math.ceil(n_est / cap)) if n_est else 1
    pu0 = np.zeros(cap, np.float32)
    pv0 = np.zeros(cap, np.float32)
    pu1 = np.zeros(cap, np.float32)
    pv1 = np.zeros(cap, np.float32)
    po = np.zeros(cap, np.int32)
    npairs = np.zeros(1, np.int64)
    cand = np.zeros(1, np.int64)
    last_t = np.full((h, w), -1, np.int64)
    last_u = np.zeros((h, w))
    last_v = np.zeros((h, w))
    open_pair = np.full((h, w), -1, np.int64)
    t_lo, t_hi = None, None
    batch = config.batch
    chunk = max(batch, config.chunk - config.chunk % batch)
    it: Iterable[np.ndarray] = _iter_chunks(events, chunk)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="event map", unit="chunk")
    for ev in _chain_aligned(it, batch, chunk):
        _check_event_chunk(ev, w, h)
        if len(ev) == 0:
            continue
        total += len(ev)
        t_lo = int(ev["t"][0]) if t_lo is None else t_lo
        t_hi = int(ev["t"][-1])
        if config.hot_pixel_filter:
            ev = ev[keep[ev["y"], ev["x"]] > 0]
            if len(ev) == 0:
                continue
        d = events_to_directions(ev, camera, traj_t_us, traj_q, batch=batch)
        # the docs/FORMAT.md mapping, vectorised (libm beats numba's scalar atan2); phi in (-pi, pi].
        u = np.arctan2(d[:, 0], d[:, 2])
        u[u <= -math.pi] = math.pi
        u *= W / (2 * math.pi)
        u += 0.5 * W
        v = np.arcsin(np.clip(d[:, 1], -1.0, 1.0))
        v *= H / math.pi
        v += 0.5 * H
        del d
        K.accumulate_events(u, v, np.ascontiguousarray(ev["x"]), np.ascontiguousarray(ev["y"]),
                            np.ascontiguousarray(ev["t"]).astype(np.int64),
                            np.ascontiguousarray(ev["p"]).astype(np.int32), E, last_t, last_u, last_v,
                            open_pair, pair_every, cand, pu0, pv0, pu1, pv1, po, npairs)
    info["num_events"] = int(total)
    info["num_events_used"] = int(round(E.sum()))  # votes that stayed inside the rows
    info["t_event_range_us"] = [t_lo, t_hi]
    info["time_event_map_s"] = time.perf_counter() - t_start
    if t_range_us is None:
        if t_lo is None:
            raise PanoScanError("no events and no time range: cannot build the event context")
        t_range_us = (t_lo, t_hi)
    t1 = time.perf_counter()
    M, S, steps = motion_tensor(camera, traj_t_us, traj_q, H, W, t_range_us, config=config)
    info["time_motion_s"] = time.perf_counter() - t1
    info["motion_steps"] = steps
    info["t_range_us"] = [int(t_range_us[0]), int(t_range_us[1])]
    pairs = None
    if config.max_pairs > 0:
        k = int(npairs[0])
        pairs = np.stack([pu0[:k], pv0[:k], pu1[:k], pv1[:k], po[:k].astype(np.float32)], axis=1)
        info["pairs"] = k
        info["pair_every"] = pair_every
        info["pair_candidates"] = int(cand[0])
    cov = (S > 0) if coverage_mask is None else np.asarray(coverage_mask).astype(bool)
    if cov.shape != (H, W):
        raise PanoScanError(f"coverage mask must have shape {(H, W)}, got {cov.shape}")
    info["coverage_source"] = "S > 0" if coverage_mask is None else "given"
    ctx = EventContext(H=H, W=W, E=E, M=M, S=S, coverage=cov, sensor=sensor, config=config, pairs=pairs,
                       info=info)
    info["time_total_s"] = time.perf_counter() - t_start
    return ctx


def _chain_aligned(chunks: Iterable[np.ndarray], batch: int, chunk: int) -> Iterator[np.ndarray]:
    """Re-cut a chunk stream so every chunk but the last is a multiple of ``batch`` (stable batches)."""
    rest: np.ndarray | None = None
    for ev in chunks:
        if rest is not None and len(rest):
            ev = np.concatenate([rest, ev])
        n = len(ev) - len(ev) % batch
        if n:
            yield ev[:n]
        rest = ev[n:]
    if rest is not None and len(rest):
        yield rest


def _lut(camera: Any, pad_px: float = 24.0) -> tuple[np.ndarray, float, float, float]:
    """Border-distance lookup table over normalised pinhole coordinates (cells of 1 sensor px).

    Returns ``(lut (ny, nx, 2) float32, x0, y0, cells per unit)``: for each cell centre (x/z, y/z), the
    distance in sensor px of its (distorted) projection to the nearest vertical and horizontal sensor edge,
    negative outside; -1e3 where the lens model is not invertible.
    """
    w, h = int(camera.width), int(camera.height)
    n = 16
    xs = np.concatenate([np.linspace(-0.5, w - 0.5, 4 * n), np.full(4 * n, w - 0.5),
                         np.linspace(w - 0.5, -0.5, 4 * n), np.full(4 * n, -0.5)])
    ys = np.concatenate([np.full(4 * n, -0.5), np.linspace(-0.5, h - 0.5, 4 * n),
                         np.full(4 * n, h - 0.5), np.linspace(h - 0.5, -0.5, 4 * n)])
    b = np.asarray(camera.unproject(np.stack([xs, ys], axis=-1)), dtype=np.float64)
    z = np.maximum(b[:, 2], 0.1)  # fisheyes beyond ~84 deg off-axis are cut there
    xn, yn = b[:, 0] / z, b[:, 1] / z
    f = max(float(camera.fx), float(camera.fy))
    lim = 10.0
    x0, x1 = max(xn.min(), -lim), min(xn.max(), lim)
    y0, y1 = max(yn.min(), -lim), min(yn.max(), lim)
    pad = pad_px / f  # > half of the largest per-step sensor motion, so entry ramps start outside
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    linv = f
    nx = int(math.ceil((x1 - x0) * linv))
    ny = int(math.ceil((y1 - y0) * linv))
    gx = x0 + (np.arange(nx) + 0.5) / linv
    gy = y0 + (np.arange(ny) + 0.5) / linv
    d = np.stack(np.broadcast_arrays(gx[None, :], gy[:, None], 1.0), axis=-1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    px, valid = camera.project(d)
    px = np.asarray(px, dtype=np.float64)
    lut = np.empty((ny, nx, 2), np.float32)
    lut[..., 0] = np.minimum(px[..., 0] + 0.5, w - 0.5 - px[..., 0])
    lut[..., 1] = np.minimum(px[..., 1] + 0.5, h - 0.5 - px[..., 1])
    # outside the lens model's invertible range (or behind): far outside
    inside_rect = (lut[..., 0] >= 0) & (lut[..., 1] >= 0)
    lut[~np.asarray(valid, dtype=bool) & inside_rect] = -1e3
    lut[~np.isfinite(lut)] = -1e3
    return np.ascontiguousarray(lut), float(x0), float(y0), float(linv)


def _border_bearings(camera: Any, spacing: float) -> np.ndarray:
    w, h = int(camera.width), int(camera.height)
    nx = max(2, int(math.ceil(w / spacing)) + 1)
    ny = max(2, int(math.ceil(h / spacing)) + 1)
    xs = np.linspace(-0.5, w - 0.5, nx)
    ys = np.linspace(-0.5, h - 0.5, ny)
    px = np.concatenate([np.stack([xs, np.full(nx, -0.5)], -1), np.stack([xs, np.full(nx, h - 0.5)], -1),
                         np.stack([np.full(ny, -0.5), ys], -1), np.stack([np.full(ny, w - 0.5), ys], -1)])
    return np.asarray(camera.unproject(px), dtype=np.float64)


def _greedy_bounds(dist: np.ndarray, cap_px: float, cap_n: int) -> np.ndarray:
    """Indices (into the fine grid) where steps start.

    Each step moves at most ``cap_px`` (unless one fine interval alone does) and spans at most ``cap_n``
    fine intervals.
    """
    out = []
    acc = 0.0
    n = 0
    for i, d in enumerate(dist.tolist()):
        if n and (acc + d > cap_px or n >= cap_n):
            out.append(i)
            acc = 0.0
            n = 0
        acc += d
        n += 1
    return np.asarray(out, dtype=np.int64)


def motion_tensor(camera: Any, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int,
                  t_range_us: tuple[int, int], *, config: ContextConfig | None = None
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Motion tensor M (H x W x 2 x 2), coverage S (H x W) and the number of time steps used.

    Time steps are placed so that the fastest footprint pixel moves at most ``max_step_px`` (latitudes
    beyond ``acos(min_cos_lat)`` excepted) and no step is longer than ``max_step_s``; each step uses the
    rotation at its mid time and the mean world-frame angular velocity over it, and visits only the
    bounding box of the footprint (from the sensor border's projection, 2 px margin; the whole width when
    a pole is inside).
    """
    from benchmark.metrics import _rf_kernels as K
    from panoscan.geometry import (
        interpolate_quats,
        quat_conjugate,
        quat_multiply,
        quat_to_matrix,
        quat_to_rotvec,
    )

    config = config or ContextConfig()
    t0, t1 = float(t_range_us[0]), float(t_range_us[1])
    Muu = np.zeros((H, W))
    Muv = np.zeros((H, W))
    Mvv = np.zeros((H, W))
    S = np.zeros((H, W))
    if not t1 > t0:
        return np.zeros((H, W, 2, 2)), S, 0
    kpx = W / (2 * math.pi)
    # 1. fine grid (<= 1 ms and <= a quarter of the step cap) -> footprint speed bound -> step boundaries.
    fine_dt = min(1000.0, config.max_step_s * 1e6 / 4)
    nf = int(math.ceil((t1 - t0) / fine_dt)) + 1
    tf = np.linspace(t0, t1, nf)
    qf = interpolate_quats(traj_t_us, traj_q, tf)
    rel = quat_multiply(qf[1:], quat_conjugate(qf[:-1]))
    ang = np.linalg.norm(quat_to_rotvec(rel), axis=-1)  # rad per fine interval
    coarse = _border_bearings(camera, max(camera.width, camera.height) / 16)
    Rf = quat_to_matrix(qf[:-1])
    lat_y = np.abs(coarse @ Rf[:, 1, :].T).max(axis=0)  # |d_y| of the border samples
    cos_lat = np.maximum(np.sqrt(np.clip(1 - lat_y ** 2, 0, 1)), config.min_cos_lat)
    dist = kpx * ang / cos_lat  # px moved by the fastest footprint pixel per fine interval
    # greedy: a new step starts when the accumulated motion or duration would exceed its cap
    max_fine = max(1, int(config.max_step_s * 1e6 / fine_dt))
    bounds = _greedy_bounds(dist, config.max_step_px, max_fine)
    # a fine interval that alone moves more than max_step_px is split evenly
    idx = np.unique(np.concatenate([[0], bounds, [nf - 1]]))
    edges = [tf[idx[:-1]]]
    big = np.flatnonzero(dist > config.max_step_px)
    if big.size:
        extra = []
        for i in big:
            k = int(math.ceil(dist[i] / config.max_step_px))
            extra.append(tf[i] + (tf[i + 1] - tf[i]) * np.arange(1, k) / k)
        edges.append(np.concatenate(extra))
    te = np.unique(np.concatenate(edges + [[t1]]))
    ta, tb = te[:-1], te[1:]
    tm = 0.5 * (ta + tb)
    qa = interpolate_quats(traj_t_us, traj_q, ta)
    qb = interpolate_quats(traj_t_us, traj_q, tb)
    omega = quat_to_rotvec(quat_multiply(qb, quat_conjugate(qa))) / ((tb - ta)[:, None] * 1e-6)
    moving = np.linalg.norm(omega, axis=-1) > 0
    tm, ta, tb, omega = tm[moving], ta[moving], tb[moving], omega[moving]
    n = tm.shape[0]
    if n == 0:
        return np.zeros((H, W, 2, 2)), S, 0
    R = np.ascontiguousarray(quat_to_matrix(interpolate_quats(traj_t_us, traj_q, tm)))
    dt = (tb - ta) * 1e-6
    # 2. footprint boxes from the border (a sample every 2 sensor px; the 2-px box margin covers the rest)
    border = _border_bearings(camera, 2.0)
    v0 = np.zeros(n, np.int64)
    v1 = np.zeros(n, np.int64)
    u0 = np.zeros(n, np.int64)
    ul = np.zeros(n, np.int64)
    margin = 2
    for s in range(0, n, 2048):
        Rs = R[s:s + 2048]
        d = np.matmul(border[None], np.swapaxes(Rs, 1, 2))  # (n, b, 3) world directions
        u = (np.arctan2(d[..., 0], d[..., 2]) / (2 * math.pi) + 0.5) * W
        v = (np.arcsin(np.clip(d[..., 1], -1, 1)) / math.pi + 0.5) * H
        vlo = np.floor(v.min(axis=1)).astype(np.int64) - margin
        vhi = np.ceil(v.max(axis=1)).astype(np.int64) + margin + 1
        us = np.sort(u, axis=1)
        gaps = np.concatenate([np.diff(us, axis=1), (us[:, :1] + W - us[:, -1:])], axis=1)
        g = np.argmax(gaps, axis=1)
        rows = np.arange(len(Rs))
        start = us[rows, (g + 1) % us.shape[1]]
        width = W - gaps[rows, g]
        ustart = np.floor(start).astype(np.int64) - margin
        ulen = np.ceil(width).astype(np.int64) + 2 * margin + 2
        # poles inside the footprint: full width, box extended to the pole
        for sign in (-1.0, 1.0):
            dc = Rs[:, 1, :] * sign  # R^T (0, sign, 0)
            _, ok = camera.project(dc)
            ok = np.asarray(ok, dtype=bool)
            ustart[ok] = 0
            ulen[ok] = W
            if sign < 0:
                vlo[ok] = 0
            else:
                vhi[ok] = H
        v0[s:s + 2048] = np.clip(vlo, 0, H)
        v1[s:s + 2048] = np.clip(vhi, 0, H)
        ulen = np.minimum(ulen, W)
        u0[s:s + 2048] = np.mod(ustart, W)
        ul[s:s + 2048] = ulen
    # largest sensor-plane motion of one step (pinhole: |d px / dt| <= f |omega| (1 + r^2))
    r2 = float(np.max((border[:, 0] ** 2 + border[:, 1] ** 2) / np.maximum(border[:, 2], 0.1) ** 2))
    f = max(float(camera.fx), float(camera.fy))
    max_move = f * (1.0 + r2) * float(np.max(np.linalg.norm(omega, axis=-1) * dt))
    edge = 1.0 + 0.5 * max_move
    lut, lx0, ly0, linv = _lut(camera, pad_px=max(24.0, edge + 2.0))
    theta = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 2 * math.pi
    K.accumulate_motion(R, np.ascontiguousarray(omega), dt, v0, v1, u0, ul, np.sin(theta), np.cos(theta),
                        np.sin(phi), np.cos(phi), lut, lx0, ly0, linv, float(camera.fx), float(camera.fy),
                        edge, Muu, Muv, Mvv, S)
    M = np.empty((H, W, 2, 2))
    M[..., 0, 0] = Muu
    M[..., 0, 1] = Muv
    M[..., 1, 0] = Muv
    M[..., 1, 1] = Mvv
    return M, S, int(n)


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
    """I'(d) = I(R0^T d): the panorama rotated by R0 (spline resampling, wrapping in u)."""
    from scipy.ndimage import map_coordinates

    H, W = I.shape
    theta = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 2 * math.pi
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    d = np.stack([ct * np.sin(phi)[None], np.broadcast_to(st, (H, W)), ct * np.cos(phi)[None]], axis=-1)
    ds = d @ R0  # rows: R0^T d
    u = (np.arctan2(ds[..., 0], ds[..., 2]) / (2 * math.pi) + 0.5) * W - 0.5
    v = (np.arcsin(np.clip(ds[..., 1], -1, 1)) / math.pi + 0.5) * H - 0.5
    pad = 4
    Ip = np.pad(I, ((pad, pad), (pad, pad)), mode="wrap")
    Ip[:pad] = Ip[pad:pad + 1]
    Ip[-pad:] = Ip[-pad - 1:-pad]
    return map_coordinates(Ip, [v + pad, u + pad], order=order, mode="nearest")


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
