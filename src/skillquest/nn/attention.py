"""Pre-norm transformer blocks with causal masks and a key/value cache for decoding.

One implementation serves the tokenizer's encoder (self-attention), its decoder (self- and
cross-attention) and the skill prior (self-attention with a cache). Parameter layout and
sizes match `torch.nn.TransformerEncoderLayer(norm_first=True, activation="gelu")`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class KVCache:
    """Keys and values of the positions seen so far, one entry per layer."""

    keys: list[Tensor | None]
    values: list[Tensor | None]

    @classmethod
    def empty(cls, num_layers: int) -> KVCache:
        return cls([None] * num_layers, [None] * num_layers)

    @property
    def length(self) -> int:
        k = self.keys[0]
        return 0 if k is None else k.shape[-2]


def _split_heads(x: Tensor, heads: int) -> Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    b, h, n, dh = x.shape
    return x.transpose(1, 2).reshape(b, n, h * dh)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(
        self,
        x: Tensor,
        causal: bool,
        cache: KVCache | None = None,
        layer: int = 0,
    ) -> Tensor:
        q, k, v = (_split_heads(t, self.heads) for t in self.qkv(x).chunk(3, dim=-1))
        past = 0
        if cache is not None:
            past_k, past_v = cache.keys[layer], cache.values[layer]
            if past_k is not None and past_v is not None:
                past = past_k.shape[-2]
                k, v = torch.cat([past_k, k], dim=-2), torch.cat([past_v, v], dim=-2)
            cache.keys[layer], cache.values[layer] = k, v
        mask, is_causal = None, False
        if causal and past == 0:
            is_causal = x.shape[1] > 1
        elif causal and x.shape[1] > 1:
            # New positions see all cached ones and the new ones up to themselves.
            q_pos = torch.arange(past, past + x.shape[1], device=x.device)
            mask = torch.arange(k.shape[-2], device=x.device)[None, :] <= q_pos[:, None]
        y = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=is_causal,
        )
        return self.out(_merge_heads(y))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        q = _split_heads(self.q(x), self.heads)
        k, v = (_split_heads(t, self.heads) for t in self.kv(memory).chunk(2, dim=-1))
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(_merge_heads(y))


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, dropout: float, expansion: int = 4) -> None:
        super().__init__(
            nn.Linear(dim, expansion * dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(expansion * dim, dim),
        )


class TransformerBlock(nn.Module):
    """Pre-norm block: self-attention, optional cross-attention to a memory, feed-forward."""

    def __init__(self, dim: int, heads: int, dropout: float, cross_attention: bool = False):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = SelfAttention(dim, heads, dropout)
        self.cross_attn: CrossAttention | None = None
        if cross_attention:
            self.norm_cross = nn.LayerNorm(dim)
            self.cross_attn = CrossAttention(dim, heads, dropout)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        causal: bool,
        memory: Tensor | None = None,
        cache: KVCache | None = None,
        layer: int = 0,
    ) -> Tensor:
        x = x + self.drop(self.self_attn(self.norm_self(x), causal, cache, layer))
        if self.cross_attn is not None:
            if memory is None:
                raise ValueError("a cross-attention block needs a memory to attend to")
            x = x + self.drop(self.cross_attn(self.norm_cross(x), memory))
        return x + self.drop(self.ff(self.norm_ff(x)))


class Transformer(nn.Module):
    """A stack of `TransformerBlock`s followed by a final LayerNorm."""

    def __init__(
        self,
        dim: int,
        layers: int,
        heads: int,
        dropout: float,
        causal: bool,
        cross_attention: bool = False,
    ) -> None:
        super().__init__()
        self.causal = causal
        self.blocks = nn.ModuleList(
            TransformerBlock(dim, heads, dropout, cross_attention) for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)

    def new_cache(self) -> KVCache:
        return KVCache.empty(len(self.blocks))

    def forward(
        self, x: Tensor, memory: Tensor | None = None, cache: KVCache | None = None
    ) -> Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x, self.causal, memory, cache, i)
        return self.norm(x)
