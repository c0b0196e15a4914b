"""Full-reference metrics on luma (or RGB) in [0, 1]: PSNR, SSIM, and the alignment applied before them.

Conventions (the reference table of REFERENCES.md section 2 is reproduced with them):

- Inputs are H x W luma or H x W x 3 RGB float arrays in [0, 1]; ``pred`` and ``gt`` have the same shape.
  ``mask`` (H x W, bool or 0/1) selects the scored pixels: for a benchmark scene it is the ground-truth
  coverage AND the method's validity mask; ``None`` scores every pixel.
- PSNR: ``10 log10(data_range^2 / MSE)``, the MSE taken over every channel of the masked pixels (RGB inputs
  are scored on all three channels, as skimage does); identical images give ``inf``.
- SSIM: scikit-image's SSIM with ``gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
  data_range=1``; RGB inputs are first turned into luma with OpenCV's RGB2GRAY weights (0.299, 0.587, 0.114).
  **How the mask enters SSIM windows**: the SSIM map is computed on the two images as given, and averaged
  over the pixels whose whole 11 x 11 Gaussian window (the filter's support: radius ``int(3.5 sigma + 0.5)
  = 5``) lies inside the mask and inside the image, i.e. over the mask eroded by an 11 x 11 square with the
  outside of the image counting as unmasked. No pixel outside the mask therefore enters any window that is
  counted, nothing is filled in, and ``mask=None`` (or a full mask) gives exactly skimage's mean SSIM (which
  drops the same 5-pixel image border). Panoramas are not wrapped in longitude. Mask parts thinner than 11
  pixels contribute nothing; when no pixel qualifies, SSIM is NaN and a :class:`MetricWarning` says why.
- Alignment (:func:`align`) is applied to ``pred`` before scoring and recorded with the scores:
  ``none`` (the default and the paper's protocol), ``affine`` (least-squares gain and offset of ``pred``
  fitted to ``gt`` over the masked pixels, applied everywhere, clipped to [0, 1]) and ``histogram`` (exact
  CDF matching of ``pred``'s masked values to ``gt``'s masked values). RGB is aligned per channel.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from benchmark.metrics._images import as_image, as_mask, as_pair, to_gray
from benchmark.metrics.base import Metric
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["psnr", "ssim", "ssim_map", "align", "score_full_reference", "ALIGNMENTS", "SSIM_SETTINGS",
           "SSIM_WIN", "MetricWarning", "PSNR", "SSIM"]

#: The alignment modes of :func:`align`.
ALIGNMENTS: tuple[str, ...] = ("none", "affine", "histogram")

#: scikit-image SSIM settings of the reference protocol (REFERENCES.md section 2).
SSIM_SETTINGS: Mapping[str, Any] = {"gaussian_weights": True, "sigma": 1.5, "use_sample_covariance": False,
                                    "data_range": 1.0}

#: Side of the square support of SSIM's Gaussian window (skimage: 2 * int(3.5 * 1.5 + 0.5) + 1).
SSIM_WIN = 2 * int(3.5 * 1.5 + 0.5) + 1


class MetricWarning(UserWarning):
    """A metric is undefined for this input and returns NaN; the message says why."""


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB over the masked pixels (all channels); ``inf`` when identical.

    Args:
        pred: H x W or H x W x 3 values in [0, 1].
        gt: the reference, same shape.
        mask: H x W bool/0-1, the pixels scored; ``None`` for all.
        data_range: the peak value (1 for images in [0, 1]).

    Raises:
        PanoScanError: invalid images or mask, or ``data_range <= 0``.
    """
    if not (isinstance(data_range, (int, float)) and math.isfinite(data_range) and data_range > 0):
        raise PanoScanError(f"psnr: data_range must be a positive number, got {data_range!r}")
    p, g = as_pair(pred, gt)
    m = as_mask(mask, p.shape)
    d2 = (p - g) ** 2
    mse = float(d2.mean() if m is None else d2[m].mean())
    if mse == 0.0:
        return math.inf
    return float(10.0 * math.log10(data_range ** 2 / mse))


def _ssim_valid(shape: tuple[int, int], mask: np.ndarray | None) -> np.ndarray:
    """Pixels whose whole SSIM window lies inside ``mask`` and inside the image."""
    from scipy import ndimage

    base = np.ones(shape, dtype=np.uint8) if mask is None else mask.astype(np.uint8)
    return ndimage.minimum_filter(base, size=SSIM_WIN, mode="constant", cval=0).astype(bool)


def _ssim_map(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    from skimage.metrics import structural_similarity

    _, smap = structural_similarity(to_gray(g), to_gray(p), full=True, **SSIM_SETTINGS)
    return smap


def ssim_map(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The per-pixel SSIM map (H x W, float64; of the luma for RGB) with the skimage settings."""
    return _ssim_map(*as_pair(pred, gt, min_side=SSIM_WIN))


def ssim(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM (skimage, Gaussian sigma 1.5) over masked pixels whose whole 11 x 11 window is in the mask.

    RGB inputs are scored on their BT.601 luma. NaN (with a :class:`MetricWarning`) when no pixel of the
    mask has its whole window inside it. See the module docstring for the window rule.

    Args:
        pred: H x W or H x W x 3 values in [0, 1], at least 11 x 11.
        gt: the reference, same shape.
        mask: H x W bool/0-1, the pixels scored; ``None`` for all.

    Raises:
        PanoScanError: invalid images or mask.
    """
    p, g = as_pair(pred, gt, min_side=SSIM_WIN)
    m = as_mask(mask, p.shape)
    smap = _ssim_map(p, g)
    valid = _ssim_valid(smap.shape, m)
    if not valid.any():
        warnings.warn(f"ssim: no masked pixel has its whole {SSIM_WIN} x {SSIM_WIN} window inside the mask "
                      f"({int(m.sum()) if m is not None else 0} masked pixels); SSIM is NaN",
                      MetricWarning, stacklevel=2)
        return math.nan
    return float(smap[valid].mean(dtype=np.float64))


def _affine_channel(p: np.ndarray, g: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, float, float]:
    pv, gv = p[m], g[m]
    pm, gm = pv.mean(), gv.mean()
    if pv.max() == pv.min():  # constant: the best fit is the mean of gt
        gain = 0.0
    else:
        d = pv - pm
        gain = float((d * (gv - gm)).sum() / (d * d).sum())
    offset = float(gm - gain * pm)
    return np.clip(gain * p + offset, 0.0, 1.0), gain, offset


def _histogram_channel(p: np.ndarray, g: np.ndarray, m: np.ndarray) -> np.ndarray:
    pv, gs = p[m], np.sort(g[m])
    values, counts = np.unique(pv, return_counts=True)
    start = np.cumsum(counts) - counts
    target = np.add.reduceat(gs, start) / counts  # mean of gt's order statistics over each value's ranks
    if values.size == 1:
        return np.full_like(p, target[0])
    return np.interp(p, values, target)


def align(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
          mode: str = "none") -> tuple[np.ndarray, dict[str, Any]]:
    """Align ``pred``'s intensities to ``gt`` over the masked pixels before scoring.

    Modes:
        ``none``: ``pred`` unchanged (the paper's protocol).
        ``affine``: ``gain * pred + offset`` with the least-squares gain and offset over the masked pixels
        (gain 0 and offset = the masked mean of ``gt`` when ``pred`` is constant there), applied to every
        pixel and clipped to [0, 1].
        ``histogram``: exact CDF matching: the k-th smallest masked value of ``pred`` becomes the k-th
        smallest masked value of ``gt`` (tied values of ``pred`` share the mean of their ranks' ``gt``
        values, so the map stays a monotone function of the value); pixels outside the mask are mapped by
        linear interpolation of that function, clamped at its ends. Without ties the masked histogram of the
        result equals ``gt``'s exactly.

    RGB images are aligned channel by channel.

    Args:
        pred: H x W or H x W x 3 values in [0, 1].
        gt: the reference, same shape.
        mask: H x W bool/0-1 pixels that drive the fit; ``None`` for all.
        mode: one of :data:`ALIGNMENTS`.

    Returns:
        ``(aligned, info)``: a new float64 array in [0, 1], and a JSON-able record
        ``{"mode": ..., "gain": ..., "offset": ...}`` (gain/offset for ``affine`` only; lists for RGB).

    Raises:
        UnknownNameError: unknown mode.
        PanoScanError: invalid images or mask.
    """
    if mode not in ALIGNMENTS:
        raise unknown_name("alignment", mode, ALIGNMENTS)
    p, g = as_pair(pred, gt)
    m = as_mask(mask, p.shape)
    if m is None:
        m = np.ones(p.shape[:2], dtype=bool)
    info: dict[str, Any] = {"mode": mode}
    if mode == "none":
        return p, info
    chans = [(p, g)] if p.ndim == 2 else [(p[..., c], g[..., c]) for c in range(p.shape[2])]
    if mode == "affine":
        fits = [_affine_channel(pc, gc, m) for pc, gc in chans]
        out = [f[0] for f in fits]
        gains, offsets = [f[1] for f in fits], [f[2] for f in fits]
        info.update(gain=gains[0] if p.ndim == 2 else gains, offset=offsets[0] if p.ndim == 2 else offsets)
    else:
        out = [_histogram_channel(pc, gc, m) for pc, gc in chans]
    aligned = out[0] if p.ndim == 2 else np.stack(out, axis=-1)
    return np.clip(aligned, 0.0, 1.0), info


def score_full_reference(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                         alignment: str = "none", metrics: Iterable[str] = ("psnr", "ssim", "lpips"),
                         metric_args: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Align ``pred`` to ``gt`` once, then score it with each named full-reference metric.

    Metrics are looked up in the registry group ``metrics`` (so plugins work) and must be of kind
    ``full_reference``.

    Args:
        pred: H x W or H x W x 3 values in [0, 1].
        gt: the reference, same shape.
        mask: H x W bool/0-1 pixels scored (and used by the alignment fit); ``None`` for all.
        alignment: one of :data:`ALIGNMENTS`.
        metrics: registry names, scored in this order.
        metric_args: extra keyword arguments per metric name (e.g. ``{"lpips": {"device": "cuda"}}``).

    Returns:
        ``{"alignment": <align()'s info>, "values": {name: float}}`` (JSON-able apart from ``inf``/NaN).

    Raises:
        UnknownNameError: an unknown metric or alignment.
        PanoScanError: a metric that is not full-reference, or invalid inputs.
    """
    from panoscan import registry

    metrics = list(metrics)
    objs = {}
    for name in metrics:
        obj = registry.get("metrics", name)
        if getattr(obj, "kind", None) != "full_reference":
            raise PanoScanError(f"metric {name!r} is of kind {getattr(obj, 'kind', None)!r}, not "
                                "'full_reference'; score it with its own inputs")
        objs[name] = obj
    aligned, info = align(pred, gt, mask, alignment)
    g = as_image(gt, "gt")
    extra = metric_args or {}
    values = {name: float(obj(aligned, g, mask, **dict(extra.get(name, {})))) for name, obj in objs.items()}
    return {"alignment": info, "values": values}


PSNR = Metric(name="psnr", fn=psnr, higher_is_better=True, range=(0.0, math.inf), kind="full_reference",
              unit="dB")
SSIM = Metric(name="ssim", fn=ssim, higher_is_better=True, range=(-1.0, 1.0), kind="full_reference")
