"""The E2VID+ recurrent network (Stoffregen et al. 2020, after Rebecq et al. 2019), written for PanoScan.

Head 5x5 conv ``B -> C``; ``num_encoders`` stride-2 5x5 conv encoders (channels doubling), each followed by a
ConvLSTM (3x3 gates, order: input, forget, output, cell); ``num_residual_blocks`` residual blocks at the
bottleneck; decoders = bilinear x2 upsampling then a 5x5 conv, with additive skip connections; a 1x1 head on
(decoder + head features); no final activation (E2VID+; the original E2VID has a sigmoid). The input is
zero-padded to a multiple of ``2 ** num_encoders`` and the output cropped back.

The module is functional in its recurrence: ``forward(x, states) -> (image, states)``; a ``None`` state
starts from zeros. This module imports torch: import it lazily.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from panoscan.errors import PanoScanError

__all__ = ["NetConfig", "E2VIDNet", "ConvLSTM"]

State = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class NetConfig:
    """The network's shape.

    Attributes:
        num_bins: voxel bins B (input channels).
        base_channels: C, the head's output channels (E2VID: 32).
        num_encoders: stride-2 recurrent encoders (E2VID+: 3, E2VID: 4).
        num_residual_blocks: residual blocks at the bottleneck.
        kernel_size: head, encoder and decoder kernels (5).
        final_activation: ``none`` (E2VID+) or ``sigmoid`` (E2VID).
        normalise_input: the original E2VID's non-zero mean/std voxel normalisation (E2VID+: raw voxels).
    """

    num_bins: int = 5
    base_channels: int = 32
    num_encoders: int = 3
    num_residual_blocks: int = 2
    kernel_size: int = 5
    final_activation: str = "none"
    normalise_input: bool = False

    def __post_init__(self) -> None:
        for name in ("num_bins", "base_channels", "num_encoders", "kernel_size"):
            if int(getattr(self, name)) < 1:
                raise PanoScanError(f"e2vid network: {name} must be >= 1, got {getattr(self, name)}")
        if self.num_residual_blocks < 0 or self.kernel_size % 2 == 0:
            raise PanoScanError(f"e2vid network: num_residual_blocks must be >= 0 and kernel_size odd, got "
                                f"{self.num_residual_blocks}, {self.kernel_size}")
        if self.final_activation not in ("none", "sigmoid"):
            raise PanoScanError(f"e2vid network: final_activation must be 'none' or 'sigmoid', got "
                                f"{self.final_activation!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields."""
        return asdict(self)


class ConvLSTM(nn.Module):
    """A convolutional LSTM cell: one 3x3 conv of [input, hidden] gives the four gates."""

    def __init__(self, channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.channels = channels
        self.gates = nn.Conv2d(2 * channels, 4 * channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, state: State | None) -> State:
        """One step: returns the new (hidden, cell)."""
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.channels, x.shape[2], x.shape[3])
            state = (zeros, zeros)
        hidden, cell = state
        i, f, o, g = self.gates(torch.cat([x, hidden], dim=1)).chunk(4, dim=1)
        cell = torch.sigmoid(f) * cell + torch.sigmoid(i) * torch.tanh(g)
        hidden = torch.sigmoid(o) * torch.tanh(cell)
        return hidden, cell


class _Encoder(nn.Module):
    def __init__(self, cin: int, cout: int, k: int) -> None:
        super().__init__()
        self.down = nn.Conv2d(cin, cout, k, stride=2, padding=k // 2)
        self.lstm = ConvLSTM(cout)

    def forward(self, x: torch.Tensor, state: State | None) -> State:
        return self.lstm(F.relu(self.down(x)), state)


class _Residual(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class _Decoder(nn.Module):
    def __init__(self, cin: int, cout: int, k: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)))


class E2VIDNet(nn.Module):
    """The recurrent UNet; ``forward(voxel N x B x H x W, states) -> (image N x 1 x H x W, states)``."""

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or NetConfig()
        c, k, n = self.cfg.base_channels, self.cfg.kernel_size, self.cfg.num_encoders
        chans = [c * 2 ** i for i in range(n + 1)]
        self.head = nn.Conv2d(self.cfg.num_bins, c, k, padding=k // 2)
        self.encoders = nn.ModuleList(_Encoder(chans[i], chans[i + 1], k) for i in range(n))
        self.resblocks = nn.ModuleList(_Residual(chans[-1]) for _ in range(self.cfg.num_residual_blocks))
        self.decoders = nn.ModuleList(_Decoder(chans[i + 1], chans[i], k) for i in reversed(range(n)))
        self.pred = nn.Conv2d(c, 1, 1)

    def forward(self, x: torch.Tensor, states: list[State | None] | None = None
                ) -> tuple[torch.Tensor, list[State]]:
        """One recurrent step on a batch of voxel grids.

        Args:
            x: N x B x H x W voxels (any H, W: padded to a multiple of 2 ** num_encoders inside).
            states: one (hidden, cell) per encoder from the previous step, or None to start.

        Returns:
            (image N x 1 x H x W, the new states).
        """
        if x.ndim != 4 or x.shape[1] != self.cfg.num_bins:
            raise PanoScanError(f"e2vid network: input must be N x {self.cfg.num_bins} x H x W, got "
                                f"{tuple(x.shape)}")
        h, w = x.shape[-2:]
        m = 2 ** self.cfg.num_encoders
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph))
        if states is None:
            states = [None] * len(self.encoders)
        head = F.relu(self.head(x))
        y = head
        skips, new_states = [], []
        for enc, st in zip(self.encoders, states):
            st = enc(y, st)
            y = st[0]
            skips.append(y)
            new_states.append(st)
        for res in self.resblocks:
            y = res(y)
        for dec, skip in zip(self.decoders, reversed(skips)):
            y = dec(y + skip)
        img = self.pred(y + head)
        if self.cfg.final_activation == "sigmoid":
            img = torch.sigmoid(img)
        return img[..., :h, :w], new_states
