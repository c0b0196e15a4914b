"""The E2Pano network (paper sections 3.2-3.3): Event Enhancement Module + Learned Spherical Reconstruction.

``E2PanoNet.forward(batch)`` takes the mapped scene at the map resolution (H x W, W = 2H):

- ``ev``: N x 1 x H x W, the normalised event image ``I_event`` in [0, 1] (0.5 = no change);
- ``V``: N x 3 x H x W, the geometry channel (unit vectors from the mapping);
- ``aux``: N x A x H x W, beyond-paper inputs of the full-resolution head (``aux_channels`` > 0 only): the
  physics channel (motion-signed polarities summed along longitude), the coverage and the log event count,

and returns the predicted luma N x 1 x H x W in [0, 1]. The stages:

1. Enhancement (section 3.2): ``I_enh = I + alpha * f(I)``, ``f`` = 3x3 conv 1 -> C + LeakyReLU, ``blocks``
   residual blocks (3x3 conv, LeakyReLU, 3x3 conv, add, LeakyReLU), 1x1 conv C -> 1 + Tanh; alpha learnable
   (init 0.1). Off (``enhance=False``): ``I_enh = I`` (the ablation's baseline).
2. Frozen encoder on ``repeat(I_enh, 3)`` (at the map resolution divided by ``enc_downsample``): VGG16's first
   stages (cpu) or DINOv2 (paper); gradients flow through it to the enhancement module (frozen, not
   detached).
3. LSR decoder: tokens on the encoder's feature grid; queries ``E_pos(V) + E_embed`` (E_pos a 3-layer MLP of
   the token's mean unit vector, E_embed a learnable embedding per token), ``layers`` transformer blocks of
   self-attention, cross-attention to ``Linear(F)`` and an MLP (pre-norm). DINOv2's tokens carry their own
   position; a CNN's do not, so with ``memory_pos`` the memory keys get ``E_pos(V)`` too.
4. Head: un-patching (a linear layer from each token to its patch of ``head_channels`` x p x p, pixel
   shuffle), then a 1x1 conv to luma (``skip_head=False``: the paper's head), or (``skip_head=True``,
   beyond-paper) a small two-level conv net (:class:`SkipHead`) over [un-patched features, I_enh, aux] at
   the full map resolution before the 1x1 conv. A sigmoid maps to [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from panoscan.errors import PanoScanError

__all__ = ["ModelConfig", "EnhancementModule", "PosMLP", "DecoderBlock", "UNetHead", "E2PanoNet",
           "build_encoder_for", "count_params"]

#: Encoders the model knows how to build, with (output key, channels, stride).
ENCODER_SPECS: dict[str, tuple[str, int, int]] = {
    "alexnet_s8": ("s8", 192, 8),     # ImageNet AlexNet (LPIPS' backbone) conv1..conv2 (relu2)
    "vgg16_s2": ("s2", 128, 2),       # VGG16 conv1_1..conv2_2 (relu2_2), 2 stages
    "vgg16_s4": ("s4", 256, 4),       # VGG16 conv1_1..conv3_3 (relu3_3), 3 stages
    "dinov2_vits14": ("s14", 384, 14),
    "dinov2_vitb14": ("s14", 768, 14),
    "dinov2_vitl14": ("s14", 1024, 14),
}


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the network (the checkpoint's sidecar stores it; defaults = the ``cpu`` config).

    Attributes:
        map_height: rows of the spherical map (columns = 2x).
        encoder: one of :data:`ENCODER_SPECS`.
        enc_downsample: the enhanced map is average-pooled by this factor before the encoder.
        patch: map pixels per query token side (the query grid is map / patch; the memory is the
            encoder's own feature grid).
        d_model: decoder width.
        layers: decoder blocks.
        heads: attention heads.
        mlp_ratio: hidden width of the blocks' MLP / d_model.
        enhance: use the Event Enhancement Module.
        enh_channels: its feature channels C.
        enh_blocks: its residual blocks (1-2).
        alpha_init: initial alpha.
        memory_pos: add E_pos(V) to the memory tokens (a CNN encoder's features carry no position).
        head_channels: channels of the un-patched feature map.
        skip_head: the full-resolution head over [features, I_enh, aux] (beyond paper).
        aux_channels: extra full-resolution inputs of the skip head (0 = none).
        unet_levels: 0 = the heads above; > 0 (beyond paper) replaces them with a U-Net of this many
            down-samplings over [I_enh, aux], the decoder's tokens joining it at the bottleneck
            (:class:`UNetHead`); needs ``skip_head``.
        unet_channels: that U-Net's channels at full resolution (doubled per level, capped at 8x).
    """

    map_height: int = 128
    encoder: str = "alexnet_s8"
    enc_downsample: int = 1
    patch: int = 16
    d_model: int = 256
    layers: int = 4
    heads: int = 8
    mlp_ratio: float = 2.0
    enhance: bool = True
    enh_channels: int = 16
    enh_blocks: int = 1
    alpha_init: float = 0.1
    memory_pos: bool = True
    head_channels: int = 16
    skip_head: bool = True
    aux_channels: int = 3
    unet_levels: int = 0
    unet_channels: int = 16

    def __post_init__(self) -> None:
        if self.encoder not in ENCODER_SPECS:
            raise PanoScanError(f"e2pano: encoder must be one of {', '.join(ENCODER_SPECS)}, got {self.encoder!r}")
        if self.enh_blocks not in (1, 2):
            raise PanoScanError(f"e2pano: enh_blocks must be 1 or 2 (paper section 3.2), got {self.enh_blocks}")
        if self.d_model % self.heads:
            raise PanoScanError(f"e2pano: d_model {self.d_model} is not a multiple of heads {self.heads}")
        p = int(self.patch)
        if p < 1 or self.map_height % p or self.map_height < p:
            raise PanoScanError(f"e2pano: map_height {self.map_height} is not a multiple of the token patch {p}")
        if self.enc_downsample < 1 or self.map_height % self.enc_downsample:
            raise PanoScanError(f"e2pano: enc_downsample {self.enc_downsample} must divide map_height")
        if self.aux_channels and not self.skip_head:
            raise PanoScanError("e2pano: aux_channels need skip_head=True (they enter the full-resolution head)")
        if self.unet_levels < 0 or (self.unet_levels and (not self.skip_head
                                                         or self.map_height % 2 ** self.unet_levels)):
            raise PanoScanError(f"e2pano: unet_levels {self.unet_levels} must be >= 0, need skip_head=True and "
                                f"2**unet_levels dividing map_height {self.map_height}")
        if self.unet_channels < 4:
            raise PanoScanError(f"e2pano: unet_channels must be >= 4, got {self.unet_channels}")

    @property
    def stride(self) -> int:
        """The encoder's output stride."""
        return ENCODER_SPECS[self.encoder][2]

    @property
    def grid(self) -> tuple[int, int]:
        """The token grid (rows, cols)."""
        return self.map_height // self.patch, 2 * self.map_height // self.patch


def count_params(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (all, or only those with ``requires_grad``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class EnhancementModule(nn.Module):
    """``I_enh = I + alpha * f(I)`` (section 3.2); ~2.6K params with C = 16 and one block, ~5K with two."""

    def __init__(self, channels: int = 16, blocks: int = 1, alpha_init: float = 0.1) -> None:
        super().__init__()
        self.stem = nn.Conv2d(1, channels, 3, padding=1)
        self.blocks = nn.ModuleList()
        for _ in range(blocks):
            self.blocks.append(nn.ModuleList([nn.Conv2d(channels, channels, 3, padding=1),
                                              nn.Conv2d(channels, channels, 3, padding=1)]))
        self.head = nn.Conv2d(channels, 1, 1)
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def refinement(self, x: torch.Tensor) -> torch.Tensor:
        """``f(I)`` in [-1, 1]."""
        h = F.leaky_relu(self.stem(x), 0.01)
        for c1, c2 in self.blocks:
            h = F.leaky_relu(h + c2(F.leaky_relu(c1(h), 0.01)), 0.01)
        return torch.tanh(self.head(h))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``I + alpha f(I)``."""
        return x + self.alpha * self.refinement(x)


class PosMLP(nn.Module):
    """``MLP_pos``: 3 layers, unit vector (3) -> ``dim`` (GELU between layers)."""

    def __init__(self, dim: int, hidden: int | None = None) -> None:
        super().__init__()
        h = hidden or dim
        self.net = nn.Sequential(nn.Linear(3, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, dim))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        """Embeddings ``[..., dim]`` of unit vectors ``[..., 3]``."""
        return self.net(v)


class DecoderBlock(nn.Module):
    """Pre-norm transformer block: self-attention, cross-attention to the memory, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.n1, self.n2, self.n3, self.nm = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        hid = int(round(dim * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(dim, hid), nn.GELU(), nn.Linear(hid, dim))

    def forward(self, q: torch.Tensor, mem_k: torch.Tensor, mem_v: torch.Tensor) -> torch.Tensor:
        """Queries N x T x D attending to themselves, then to the memory (keys ``mem_k``, values ``mem_v``)."""
        h = self.n1(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        h = self.n2(q)
        k = self.nm(mem_k)
        q = q + self.cross_attn(h, k, mem_v, need_weights=False)[0]
        return q + self.mlp(self.n3(q))


def build_encoder_for(name: str, *, pretrained: bool = True, weights_file: str | None = None) -> nn.Module:
    """The frozen encoder of a :class:`ModelConfig`.

    ``pretrained=False`` builds the structure only: for loading a checkpoint that carries the frozen
    weights, or for tests.

    VGG16 comes from ``benchmark.nn.encoders.VGG16`` with the ``vgg16`` weight set (``panoscan weights install
    vgg16``); DINOv2 from ``benchmark.nn.dinov2`` (a user's local file, ``weights_file`` or the weights cache).
    """
    from benchmark.nn.encoders import VGG16, freeze

    if name == "alexnet_s8":
        from benchmark.nn.encoders import AlexNet

        arrays = None
        if pretrained:
            from panoscan import weights as _weights

            arrays = {k: v for k, v in _weights.load("lpips").items() if k.startswith("conv")}
        return freeze(AlexStem(AlexNet(arrays)))
    if name.startswith("vgg16_"):
        stages = 2 if name == "vgg16_s2" else 3
        arrays = None
        if pretrained:
            from panoscan import weights as _weights

            arrays = _weights.load("vgg16")
        return freeze(VGG16(arrays, stages=stages))
    if name.startswith("dinov2_"):
        from benchmark.nn.dinov2 import DinoV2, convert_file

        if weights_file:
            arrays, _ = convert_file(name, weights_file)
            net = DinoV2(name)
            net.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()}, strict=True)
        elif pretrained:
            net = DinoV2.from_weights(name)
        else:
            net = DinoV2(name)
        return freeze(net)
    raise PanoScanError(f"e2pano: unknown encoder {name!r} (known: {', '.join(ENCODER_SPECS)})")


class AlexStem(nn.Module):
    """The first two conv layers of ``benchmark.nn.encoders.AlexNet`` (relu2 at stride 8).

    The deeper layers are not computed. The state dict keeps AlexNet's layout of those layers.
    """

    def __init__(self, alex: nn.Module) -> None:
        super().__init__()
        self.norm = alex.norm
        self.convs = nn.ModuleList(list(alex.convs)[:2])

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.norm(x) if self.norm is not None else x
        x = F.relu(self.convs[0](x))
        s4 = x
        x = F.max_pool2d(x, kernel_size=3, stride=2)
        x = F.relu(self.convs[1](x))
        return {"s4": s4, "s8": x}


class SkipHead(nn.Module):
    """The beyond-paper full-resolution head: a two-level conv net (full and half resolution).

    Its input is the un-patched decoder features, ``I_enh`` and the aux channels.
    """

    def __init__(self, cin: int, c: int) -> None:
        super().__init__()
        act = nn.LeakyReLU(0.01)
        self.full = nn.Sequential(nn.Conv2d(cin, c, 3, padding=1), act, nn.Conv2d(c, c, 3, padding=1), act)
        self.lo = nn.Sequential(nn.Conv2d(c, 2 * c, 3, padding=1), act, nn.Conv2d(2 * c, 2 * c, 3, padding=1), act)
        self.merge = nn.Sequential(nn.Conv2d(3 * c, c, 3, padding=1), act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.full(x)
        h = self.lo(F.avg_pool2d(f, 2))
        h = F.interpolate(h, size=f.shape[-2:], mode="bilinear", align_corners=False)
        return self.merge(torch.cat([f, h], dim=1))


def _pad_sphere(x: torch.Tensor) -> torch.Tensor:
    """Pad an equirectangular map by one column each side, circularly (longitude wraps)."""
    return F.pad(x, (1, 1, 0, 0), mode="circular")


def _upsample_sphere(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear up-sampling to ``size`` with longitude wrapping (one circular column each side, cropped)."""
    h, w = x.shape[-2:]
    f = size[1] // w
    if f * w != size[1]:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    up = F.interpolate(_pad_sphere(x), size=(size[0], size[1] + 2 * f), mode="bilinear", align_corners=False)
    return up[..., f:f + size[1]]


class _SphereConv(nn.Module):
    """Two 3x3 convolutions, longitude padded circularly (:func:`_pad_sphere`), latitude by zeros; LeakyReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, padding=(1, 0))
        self.c2 = nn.Conv2d(cout, cout, 3, padding=(1, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.c1(_pad_sphere(x)), 0.01)
        return F.leaky_relu(self.c2(_pad_sphere(x)), 0.01)


class UNetHead(nn.Module):
    """The beyond-paper U-Net head: local detail at full resolution, the LSR's global context at the bottom.

    ``levels`` down-samplings (2x2 average pooling) of [I_enh, aux]; at the bottleneck the decoder's tokens
    (resized to its grid when the token grid differs) are projected and concatenated; bilinear up-sampling
    with skip connections back to full resolution. Longitude wraps (circular padding): the seam of the
    equirectangular map is not an edge.
    """

    def __init__(self, cin: int, c: int, levels: int, token_dim: int) -> None:
        super().__init__()
        chans = [c * min(2 ** i, 8) for i in range(levels + 1)]
        self.down = nn.ModuleList()
        prev = cin
        for ch in chans[:-1]:
            self.down.append(_SphereConv(prev, ch))
            prev = ch
        self.tok = nn.Conv2d(token_dim, chans[-1], 1)
        self.bottom = _SphereConv(prev + chans[-1], chans[-1])
        self.up = nn.ModuleList()
        prev = chans[-1]
        for ch in reversed(chans[:-1]):
            self.up.append(_SphereConv(prev + ch, ch))
            prev = ch
        self.out_channels = chans[0]

    def forward(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Features (``out_channels`` x H x W) of the inputs ``x`` and the token grid ``tokens`` (N x D x h x w)."""
        skips = []
        for blk in self.down:
            x = blk(x)
            skips.append(x)
            x = F.avg_pool2d(x, 2)
        t = self.tok(tokens)
        if t.shape[-2:] != x.shape[-2:]:
            t = F.interpolate(t, size=x.shape[-2:], mode="bilinear", align_corners=False)
        x = self.bottom(torch.cat([x, t], dim=1))
        for blk, s in zip(self.up, reversed(skips)):
            x = blk(torch.cat([_upsample_sphere(x, tuple(s.shape[-2:])), s], dim=1))
        return x


class E2PanoNet(nn.Module):
    """Enhancement + frozen encoder + LSR decoder + luma head (see the module docstring)."""

    def __init__(self, cfg: ModelConfig, encoder: nn.Module) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        key, enc_ch, _ = ENCODER_SPECS[cfg.encoder]
        self.enc_key = key
        self.enhance = EnhancementModule(cfg.enh_channels, cfg.enh_blocks, cfg.alpha_init) if cfg.enhance else None
        self.encoder = encoder
        gh, gw = cfg.grid
        self.pos = PosMLP(d)
        self.embed = nn.Parameter(torch.randn(1, gh * gw, d) * 0.02)
        self.mem_proj = nn.Linear(enc_ch, d)
        self.mem_pos = PosMLP(d) if cfg.memory_pos else None
        self.blocks = nn.ModuleList(DecoderBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        p = cfg.patch
        self.unet = None
        if cfg.unet_levels:
            self.unpatch = None
            self.skip = None
            self.unet = UNetHead(1 + cfg.aux_channels, cfg.unet_channels, cfg.unet_levels, d)
            self.out = nn.Conv2d(self.unet.out_channels, 1, 1)
            return
        self.unpatch = nn.Linear(d, cfg.head_channels * p * p)
        if cfg.skip_head:
            cin = cfg.head_channels + 1 + cfg.aux_channels
            hc = max(cfg.head_channels, 16)
            self.skip = SkipHead(cin, hc)
            self.out = nn.Conv2d(hc, 1, 1)
        else:
            self.skip = None
            self.out = nn.Conv2d(cfg.head_channels, 1, 1)

    def train(self, mode: bool = True) -> E2PanoNet:
        """Train mode for everything but the frozen encoder (always eval)."""
        super().train(mode)
        self.encoder.eval()  # frozen: always in eval mode
        return self

    @property
    def alpha(self) -> float | None:
        """The enhancement's alpha (None without the module)."""
        return None if self.enhance is None else float(self.enhance.alpha.detach())

    def _token_dirs(self, V: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        """Mean unit vector of every token's patch, N x T x 3."""
        v = F.adaptive_avg_pool2d(V.float(), hw)
        v = v / v.norm(dim=1, keepdim=True).clamp_min(1e-6)
        return v.flatten(2).transpose(1, 2)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Predicted luma N x 1 x H x W in [0, 1] of a batch ``{"ev", "V", "aux"}`` (module docstring)."""
        cfg = self.cfg
        ev, V = batch["ev"], batch["V"]
        n, _, H, W = ev.shape
        if (H, W) != (cfg.map_height, 2 * cfg.map_height):
            raise PanoScanError(f"e2pano: input map {H} x {W}, the model was built for "
                                f"{cfg.map_height} x {2 * cfg.map_height}")
        enh = self.enhance(ev) if self.enhance is not None else ev
        x = F.avg_pool2d(enh, cfg.enc_downsample) if cfg.enc_downsample > 1 else enh
        feats = self.encoder(x.expand(-1, 3, -1, -1))[self.enc_key]
        gh, gw = cfg.grid
        tok_v = self._token_dirs(V, (gh, gw))
        mem = feats.flatten(2).transpose(1, 2)
        mem_v = self.mem_proj(mem)
        if self.mem_pos is not None:
            mem_k = mem_v + self.mem_pos(self._token_dirs(V, tuple(feats.shape[-2:])).to(mem_v.dtype))
        else:
            mem_k = mem_v
        q = self.pos(tok_v) + self.embed
        for blk in self.blocks:
            q = blk(q, mem_k, mem_v)
        q = self.norm(q)
        if self.unet is not None:
            parts = [enh] + ([batch["aux"].to(enh.dtype)] if cfg.aux_channels else [])
            grid = q.transpose(1, 2).reshape(n, cfg.d_model, gh, gw)
            return torch.sigmoid(self.out(self.unet(torch.cat(parts, dim=1), grid)))
        p = cfg.patch
        u = self.unpatch(q).transpose(1, 2).reshape(n, cfg.head_channels * p * p, gh, gw)
        u = F.pixel_shuffle(u, p)  # N x head_channels x H x W
        if self.skip is not None:
            parts = [u, enh.to(u.dtype)]
            if cfg.aux_channels:
                parts.append(batch["aux"].to(u.dtype))
            u = self.skip(torch.cat(parts, dim=1))
        return torch.sigmoid(self.out(u))


def param_groups(model: E2PanoNet, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay on weights of rank >= 2, none on biases, norms, alpha and embeddings."""
    decay, no = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no if p.ndim < 2 or name.endswith("embed") else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no, "weight_decay": 0.0}]


def warm_restart_lr(step: int, steps_per_epoch: int, warmup_epochs: int, cycle_epochs: int, lr_max: float,
                    lr_min: float, lr_start: float) -> float:
    """The paper's learning rate at a step: linear warm-up, then cosine warm restarts.

    Warm-up ``lr_start -> lr_max`` over ``warmup_epochs``, then cosine cycles of ``cycle_epochs`` from
    ``lr_max`` down to ``lr_min`` (warm restarts), evaluated per step.
    """
    spe = max(1, int(steps_per_epoch))
    e = step / spe
    if e < warmup_epochs:
        return lr_start + (lr_max - lr_start) * e / max(warmup_epochs, 1e-9)
    c = ((e - warmup_epochs) % cycle_epochs) / cycle_epochs
    return lr_min + 0.5 * (lr_max - lr_min) * (1 + math.cos(math.pi * c))
