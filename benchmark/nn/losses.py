"""Differentiable losses shared by the learned methods (N x C x H x W tensors in [0, 1]; masks N x 1 x H x W).

- :func:`masked_l1`: mean absolute error over the masked pixels.
- :func:`sobel_edge_loss`: L1 between the Sobel gradients (per-pixel derivatives) of the two images.
- :func:`frequency_loss`: the E2Pano paper's frequency loss (its Eq. for L_freq): the L1 distance of the FFT
  magnitude spectra plus ``phase_weight`` times the mean wrapped phase error over
  ``Omega = {|F(target)| > tau mean |F(target)|}``; computed in float32 outside any autocast.
- :class:`LPIPSLoss`: LPIPS v0.1 (``alex`` or ``vgg``) as a loss; the ``alex`` one uses the same weights and
  arithmetic as the benchmark's LPIPS metric (:mod:`benchmark.metrics.lpips_alex`), masks included (each
  image extended outside the mask by its own nearest masked pixel, the distance map averaged over the mask).

Every function returns a scalar: the mean over the batch. A mask is bool or 0/1 float, broadcast over
channels; ``None`` means every pixel.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from panoscan.errors import PanoScanError, unknown_name

__all__ = ["masked_l1", "sobel_gradients", "sobel_edge_loss", "frequency_loss", "wrapped_phase_error",
           "LPIPSLoss", "LPIPS_NETS"]

LPIPS_NETS: tuple[str, ...] = ("alex", "vgg")
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


def _check(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, who: str) -> torch.Tensor | None:
    if pred.ndim != 4 or pred.shape != target.shape:
        raise PanoScanError(f"{who}: pred and target must be N x C x H x W of one shape, got "
                            f"{tuple(pred.shape)} and {tuple(target.shape)}")
    if mask is None:
        return None
    if mask.ndim != 4 or mask.shape[0] != pred.shape[0] or mask.shape[1] != 1 or mask.shape[2:] != pred.shape[2:]:
        raise PanoScanError(f"{who}: mask must be N x 1 x H x W {(pred.shape[0], 1, *pred.shape[2:])}, "
                            f"got {tuple(mask.shape)}")
    return mask.to(pred.dtype)


def _masked_mean(err: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``err`` (N x C x H x W) over the masked pixels of each sample, then over the batch."""
    if m is None:
        return err.mean()
    m = m.expand_as(err)
    per = (err * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)
    return per.mean()


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |pred - target| over the masked pixels (per sample, then averaged over the batch)."""
    m = _check(pred, target, mask, "masked_l1")
    return _masked_mean((pred - target).abs(), m)


def sobel_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sobel derivatives ``(d/dx, d/dy)`` per channel, scaled by 1/8 (a ramp of slope a gives a).

    The border is replicated, so the outermost pixels see a one-sided difference.
    """
    k = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], dtype=x.dtype, device=x.device) / 8.0
    c = x.shape[1]
    kx = k.view(1, 1, 3, 3).repeat(c, 1, 1, 1)
    ky = k.t().contiguous().view(1, 1, 3, 3).repeat(c, 1, 1, 1)
    xp = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return F.conv2d(xp, kx, groups=c), F.conv2d(xp, ky, groups=c)


def sobel_edge_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``|gx_p - gx_t| + |gy_p - gy_t|`` (Sobel, :func:`sobel_gradients`) over the masked pixels."""
    m = _check(pred, target, mask, "sobel_edge_loss")
    gxp, gyp = sobel_gradients(pred)
    gxt, gyt = sobel_gradients(target)
    return _masked_mean((gxp - gxt).abs() + (gyp - gyt).abs(), m)


def wrapped_phase_error(zp: torch.Tensor, zt: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``min(|angle zp - angle zt|, 2 pi - |angle zp - angle zt|)`` for complex tensors, in [0, pi].

    Computed as ``|angle(zp conj(zt))|``, which is that minimum, with a finite gradient: where either
    value is (numerically) zero the phase is undefined and the error is 0 with zero gradient.
    """
    z = zp * zt.conj()
    ok = z.abs() > eps
    zr = torch.where(ok, z.real, torch.ones_like(z.real))
    zi = torch.where(ok, z.imag, torch.zeros_like(z.imag))
    return torch.atan2(zi, zr).abs() * ok


def frequency_loss(pred: torch.Tensor, target: torch.Tensor, tau: float = 0.1,
                   phase_weight: float = 1.0) -> torch.Tensor:
    """The paper's frequency loss: magnitude L1 plus ``phase_weight`` times the wrapped phase error on Omega.

    With ``F`` the orthonormal 2-D FFT over H x W (``torch.fft.fft2(norm="ortho")``, so the value does not
    grow with the image size): ``mean(| |F(p)| - |F(t)| |) + phase_weight * mean_{Omega}(wrapped phase
    error)``, ``Omega = {|F(t)| > tau * mean |F(t)|}`` per image and channel; means per image, then over
    the batch. Always float32 (autocast is disabled inside; fp16/bf16 FFT phases are too coarse).

    Raises:
        PanoScanError: mismatched shapes or ``tau < 0``.
    """
    _check(pred, target, None, "frequency_loss")
    if not (math.isfinite(tau) and tau >= 0):
        raise PanoScanError(f"frequency_loss: tau must be >= 0, got {tau}")
    with torch.autocast(device_type=pred.device.type, enabled=False):
        fp = torch.fft.fft2(pred.float(), norm="ortho")
        ft = torch.fft.fft2(target.float(), norm="ortho")
        mp, mt = fp.abs(), ft.abs()
        mag = (mp - mt).abs().flatten(1).mean(1)
        omega = (mt > tau * mt.mean(dim=(-2, -1), keepdim=True)).float()
        ph = wrapped_phase_error(fp, ft) * omega
        phase = ph.flatten(1).sum(1) / omega.flatten(1).sum(1).clamp_min(1.0)
        return (mag + phase_weight * phase).mean()


def _nearest_fill_index(mask: np.ndarray) -> np.ndarray:
    """Flat index of each pixel's nearest masked pixel (scipy EDT indices), as the LPIPS metric uses."""
    from scipy import ndimage

    rows, cols = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return (rows * mask.shape[1] + cols).reshape(-1)


class LPIPSLoss(nn.Module):
    """LPIPS v0.1 as a differentiable loss (lower is better; 0 for identical images).

    ``forward(pred, target, mask=None)``: N x 1 (luma, repeated) or N x 3 x H x W in [0, 1]; mask N x 1 x H x W.
    Per sample: without a mask (or a full one) the sum over layers of the spatial mean of the weighted
    squared difference of unit-normalised features; with a partial mask, each image is first extended
    outside the mask by its own nearest pixel inside it and the per-pixel map (layers upsampled bilinearly
    and summed) is averaged over the mask, exactly as :func:`benchmark.metrics.lpips_alex.lpips`. The batch
    mean is returned. The backbone and linear layers are frozen buffers of the module.

    Args:
        net: ``alex`` (weights: ``panoscan weights install lpips``) or ``vgg`` (``vgg16`` and ``lpips_vgg``).
    """

    def __init__(self, net: str = "alex") -> None:
        super().__init__()
        from benchmark.nn.encoders import VGG16, AlexNet, freeze
        from panoscan import weights

        if net not in LPIPS_NETS:
            raise unknown_name("LPIPS net", net, LPIPS_NETS)
        self.net_name = net
        if net == "alex":
            arrays = weights.load("lpips")
            self.net = freeze(AlexNet({k: v for k, v in arrays.items() if k.startswith("conv")}, normalise=False))
            lins = [arrays[f"lin{k}_weight"] for k in range(1, 6)]
        else:
            self.net = freeze(VGG16(weights.load("vgg16"), normalise=False))
            lw = weights.load("lpips_vgg")
            lins = [lw[f"lin{k}_weight"] for k in range(1, 6)]
        for k, w in enumerate(lins):
            self.register_buffer(f"lin{k}", torch.from_numpy(np.asarray(w, dtype=np.float32).copy()))
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)

    def _feats(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = x.expand(-1, 3, -1, -1) if x.shape[1] == 1 else x
        x = (x * 2.0 - 1.0 - self.shift) / self.scale
        return list(self.net(x).values())

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The batch mean of the per-sample LPIPS distance (see the class docstring)."""
        m = _check(pred, target, mask, "LPIPSLoss")
        if pred.shape[1] not in (1, 3):
            raise PanoScanError(f"LPIPSLoss: images must have 1 or 3 channels, got {pred.shape[1]}")
        n, c, h, w = pred.shape
        partial = None
        if m is not None:
            mb = (m[:, 0] > 0.5).cpu().numpy()
            partial = [i for i in range(n) if not mb[i].all()]
            if partial:
                pred, target = pred.clone(), target.clone()
                for i in partial:
                    if not mb[i].any():
                        raise PanoScanError(f"LPIPSLoss: the mask of sample {i} is empty")
                    idx = torch.from_numpy(_nearest_fill_index(mb[i])).to(pred.device)
                    pred[i] = pred[i].reshape(c, -1)[:, idx].reshape(c, h, w)
                    target[i] = target[i].reshape(c, -1)[:, idx].reshape(c, h, w)
        maps = []
        for k, (fp, ft) in enumerate(zip(self._feats(pred), self._feats(target))):
            npf = fp / (torch.sqrt((fp ** 2).sum(dim=1, keepdim=True)) + 1e-10)
            ntf = ft / (torch.sqrt((ft ** 2).sum(dim=1, keepdim=True)) + 1e-10)
            maps.append(F.conv2d((npf - ntf) ** 2, getattr(self, f"lin{k}")))
        per = torch.stack([mp.flatten(1).mean(1) for mp in maps]).sum(0)  # the unmasked value per sample
        if partial:
            dmap = sum(F.interpolate(mp, size=(h, w), mode="bilinear", align_corners=False) for mp in maps)
            mm = (m > 0.5).to(dmap.dtype)
            masked = (dmap * mm).flatten(1).sum(1) / mm.flatten(1).sum(1)
            sel = torch.zeros(n, dtype=torch.bool, device=per.device)
            sel[partial] = True
            per = torch.where(sel, masked, per)
        return per.mean()
