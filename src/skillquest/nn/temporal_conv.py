"""Strided and transposed 1-D convolutions over time, causal or centred.

Sequences are (B, L, C) here, as everywhere in the transformers; the transpose to Conv1d's
(B, C, L) stays inside.

Causal padding is aligned to stride blocks: output j of a stride-s layer sees inputs up to
j*s + s - 1, the last step of its own block, so a stack with total stride F gives token i a
receptive field that ends exactly at step F*(i+1) - 1. Every action of a chunk reaches some
token, and no token sees an action after its block.

Normalization is GroupNorm over the channels of each time step on its own: statistics over
the time axis (GroupNorm on a (B, C, L) tensor) would let future steps change earlier outputs.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class StepGroupNorm(nn.GroupNorm):
    """GroupNorm applied to every time step separately; input (B, L, C)."""

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        return super().forward(x.reshape(b * n, c)).view(b, n, c)


class TemporalConv(nn.Module):
    """Conv1d (or ConvTranspose1d) → per-step GroupNorm → Mish.

    A strided conv maps L steps to L / stride; a transposed one maps L to L * stride.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int,
        causal: bool,
        transposed: bool = False,
        groups: int = 8,
    ) -> None:
        super().__init__()
        if kernel_size < stride:
            raise ValueError(f"kernel size {kernel_size} is smaller than stride {stride}")
        self.stride = stride
        self.transposed = transposed
        # A strided conv pads (kernel - stride) steps, a transposed one trims as many: causal
        # pads only the past (left) and trims only the future (right).
        extra = kernel_size - stride
        past = extra // 2
        if causal:
            past = 0 if transposed else extra
        self.left, self.right = past, extra - past
        conv = nn.ConvTranspose1d if transposed else nn.Conv1d
        self.conv = conv(in_channels, out_channels, kernel_size, stride)
        self.norm = StepGroupNorm(groups, out_channels)
        self.act = nn.Mish()

    def forward(self, x: Tensor) -> Tensor:
        h = x.transpose(1, 2)
        if self.transposed:
            h = self.conv(h)
            h = h[..., self.left : h.shape[-1] - self.right]
        else:
            h = self.conv(F.pad(h, (self.left, self.right)))
        return self.act(self.norm(h.transpose(1, 2)))


class TemporalConvStack(nn.Sequential):
    def __init__(
        self,
        channels: int,
        kernel_sizes: tuple[int, ...],
        strides: tuple[int, ...],
        causal: bool,
        transposed: bool = False,
        groups: int = 8,
    ) -> None:
        super().__init__(
            *(
                TemporalConv(channels, channels, k, s, causal, transposed, groups)
                for k, s in zip(kernel_sizes, strides, strict=True)
            )
        )
