"""DINOv2 ViT-S/14, ViT-B/14, ViT-L/14 in plain torch, weights from a file the user supplies.

No package on the Python package index ships DINOv2 weights, so ``panoscan weights install dinov2_vits14
--from FILE`` converts a checkpoint the user downloaded (Meta's ``dinov2_vits14_pretrain.pth`` from
https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth, likewise ``vitb14`` /
``vitl14``; a ``.safetensors`` file with the same names works too). The file is read with
``torch.load(weights_only=True)`` (never unpickled otherwise), checked against the architecture below
(every name and shape), and its sha256 is recorded in the installed file.

Architecture (the names are the official checkpoint's): patch embedding conv 14 x 14 / 14 -> D, a class
token, learnt position embeddings for a 37 x 37 grid (518 px) interpolated bicubically to the input's grid
(scale factor ``(g + 0.1) / 37``, as the reference implementation),
``depth`` pre-norm blocks (LayerNorm eps 1e-6; multi-head self-attention with a fused qkv; LayerScale
``ls1``/``ls2``; MLP 4D with GELU), a final LayerNorm. ``vits14``: D 384, 12 blocks, 6 heads; ``vitb14``:
768, 12, 12; ``vitl14``: 1024, 24, 16. Input: N x 3|1 x H x W in [0, 1], ImageNet-normalised, padded at the
bottom/right by replication to multiples of 14. Output: ``{"s14": N x D x ceil(H/14) x ceil(W/14)}`` (the
normalised patch tokens as a map) and ``{"cls": N x D x 1 x 1}``.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from panoscan import weights as _weights
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["DinoV2", "VARIANTS", "read_state_file", "convert_file", "DOWNLOAD_URL"]

#: name -> (embed dim, depth, heads).
VARIANTS: dict[str, tuple[int, int, int]] = {"dinov2_vits14": (384, 12, 6), "dinov2_vitb14": (768, 12, 12),
                                             "dinov2_vitl14": (1024, 24, 16)}
#: Where the official checkpoints are published (the user downloads them; nothing here does).
DOWNLOAD_URL = "https://dl.fbaipublicfiles.com/dinov2/{v}/{v}_pretrain.pth"
PATCH = 14
GRID = 37
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, d = x.shape
        q, k, v = self.qkv(x).reshape(n, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(n, t, d))


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Mlp(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, PATCH, stride=PATCH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class DinoV2(nn.Module):
    """A DINOv2 ViT/14 (see the module docstring); parameter names as the official checkpoints'.

    Args:
        name: one of :data:`VARIANTS`.
    """

    strides = ("s14", "cls")

    def __init__(self, name: str) -> None:
        super().__init__()
        if name not in VARIANTS:
            raise unknown_name("DINOv2 variant", name, list(VARIANTS))
        dim, depth, heads = VARIANTS[name]
        self.name = name
        self.patch_embed = _PatchEmbed(dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + GRID * GRID, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # in the checkpoint; unused at inference
        self.blocks = nn.ModuleList(_Block(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_weights(cls, name: str) -> DinoV2:
        """The network with the installed weights of ``name`` (eval mode)."""
        net = cls(name)
        arrays = _weights.load(name)
        net.load_state_dict({k: torch.from_numpy(np.asarray(v).copy()) for k, v in arrays.items()}, strict=True)
        return net.eval()

    def _pos(self, gh: int, gw: int) -> torch.Tensor:
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (gh, gw) == (GRID, GRID):
            return self.pos_embed
        d = grid.shape[-1]
        g = grid.reshape(1, GRID, GRID, d).permute(0, 3, 1, 2)
        # as the reference: a scale factor with a 0.1 offset (output size exactly gh x gw), bicubic
        scale = ((gh + 0.1) / GRID, (gw + 0.1) / GRID)
        g = F.interpolate(g.float(), scale_factor=scale, mode="bicubic", align_corners=False).to(grid.dtype)
        return torch.cat([cls_pos, g.permute(0, 2, 3, 1).reshape(1, gh * gw, d)], dim=1)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"s14": patch-token map, "cls": class token}`` of an N x 3|1 x H x W input in [0, 1]."""
        if x.ndim != 4 or x.shape[1] not in (1, 3):
            raise PanoScanError(f"{self.name}: input must be N x 3 x H x W or N x 1 x H x W, got {tuple(x.shape)}")
        if x.shape[1] == 1:
            x = x.expand(-1, 3, -1, -1)
        x = (x - self.mean) / self.std
        h, w = x.shape[-2:]
        ph, pw = (-h) % PATCH, (-w) % PATCH
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        t = self.patch_embed(x)
        n, d, gh, gw = t.shape
        t = torch.cat([self.cls_token.expand(n, -1, -1), t.flatten(2).transpose(1, 2)], dim=1) + self._pos(gh, gw)
        for block in self.blocks:
            t = block(t)
        t = self.norm(t)
        return {"s14": t[:, 1:].transpose(1, 2).reshape(n, d, gh, gw), "cls": t[:, :1].transpose(1, 2)[..., None]}


def read_state_file(path: str | Path) -> dict[str, np.ndarray]:
    """A checkpoint's tensors as float32 arrays: ``.safetensors`` or a torch file read with weights_only.

    Raises:
        PanoScanError: the file is missing or unreadable.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise PanoScanError(f"{path} does not exist")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch / safetensors raise several types
        raise PanoScanError(f"{path}: not a readable state dict ({type(exc).__name__}: {exc})") from exc
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    if not isinstance(sd, dict):
        raise PanoScanError(f"{path}: expected a state dict (name -> tensor), got {type(sd).__name__}")
    return {str(k): v.detach().float().numpy() for k, v in sd.items() if isinstance(v, torch.Tensor)}


def convert_file(name: str, path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Check a user-supplied DINOv2 checkpoint against the architecture of ``name`` and convert it.

    Returns:
        ``(arrays, info)``: exactly the network's parameters (float32) and a record with the file's sha256.

    Raises:
        PanoScanError: a missing, unexpected or mis-shaped tensor (the message names the first few and the
            file to download).
    """
    if name not in VARIANTS:
        raise unknown_name("DINOv2 variant", name, list(VARIANTS))
    arrays = read_state_file(path)
    want = {k: tuple(v.shape) for k, v in DinoV2(name).state_dict().items()}
    missing = [k for k in want if k not in arrays]
    bad = [f"{k} {arrays[k].shape} != {want[k]}" for k in want if k in arrays and tuple(arrays[k].shape) != want[k]]
    extra = [k for k in arrays if k not in want]
    if missing or bad or extra:
        url = DOWNLOAD_URL.format(v=name)
        raise PanoScanError(f"{path} is not a {name} checkpoint: missing {missing[:3]}, wrong shapes {bad[:3]}, "
                            f"unexpected {extra[:3]} (download {url})")
    sha = _weights.sha256_bytes(Path(path).expanduser().read_bytes())
    return ({k: np.ascontiguousarray(arrays[k], dtype=np.float32) for k in want},
            {"files": {Path(path).name: {"sha256": sha}}, "from_file": str(Path(path).expanduser().resolve()),
             "conversion": "official DINOv2 state dict -> float32 arrays (names kept)"})

