"""Pre-norm transformer blocks with causal masks and a key/value cache for decoding.

One implementation serves the tokenizer's encoder (self-attention), its decoder (self- and
cross-attention) and the skill prior (self-attention with a cache). Parameter layout and
sizes match `torch.nn.TransformerEncoderLayer(norm_first=True, activation="gelu")`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest.nn.dropout import Dropout, dropout


class KVCache:
    """Keys and values of the positions seen so far, per layer, in buffers allocated once
    for `capacity` positions (appending by concatenation would copy the cache every step)."""

    def __init__(self, num_layers: int, capacity: int) -> None:
        self.capacity = capacity
        self.length = 0  # positions stored; advanced by Transformer.forward
        self.keys: list[Tensor | None] = [None] * num_layers
        self.values: list[Tensor | None] = [None] * num_layers

    def store(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """Write the new positions' keys/values; return those of all positions so far."""
        end = self.length + k.shape[-2]
        if end > self.capacity:
            raise ValueError(f"KV cache full: {end} positions for a capacity of {self.capacity}")
        if self.keys[layer] is None:
            b, h, _, dh = k.shape
            self.keys[layer] = k.new_empty(b, h, self.capacity, dh)
            self.values[layer] = v.new_empty(b, h, self.capacity, dh)
        keys, values = self.keys[layer], self.values[layer]
        assert keys is not None and values is not None
        keys[:, :, self.length : end] = k
        values[:, :, self.length : end] = v
        return keys[:, :, :end], values[:, :, :end]


def _split_heads(x: Tensor, heads: int) -> Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    b, h, n, dh = x.shape
    return x.transpose(1, 2).reshape(b, n, h * dh)


def attend(
    q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None, is_causal: bool, p: float
) -> Tensor:
    """Scaled dot-product attention; with dropout on a CPU it spells out the math path so
    that the attention-weight dropout uses the cheaper mask of `skillquest.nn.dropout`."""
    if p == 0.0 or q.device.type != "cpu":
        return F.scaled_dot_product_attention(q, k, v, mask, p, is_causal)
    scores = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))
    if is_causal:
        mask = torch.ones(q.shape[-2], k.shape[-2], dtype=torch.bool, device=q.device).tril()
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    return dropout(scores.softmax(-1), p, True) @ v


class _Attention(nn.Module):
    """Heads, dropout and the output projection shared by self- and cross-attention."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.dropout = dropout
        self.out = nn.Linear(dim, dim)

    def _output(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None, causal: bool) -> Tensor:
        y = attend(q, k, v, mask, causal, self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))


class SelfAttention(_Attention):
    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__(dim, heads, dropout)
        self.qkv = nn.Linear(dim, 3 * dim)

    def forward(
        self,
        x: Tensor,
        causal: bool,
        cache: KVCache | None = None,
        layer: int = 0,
    ) -> Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each (B, heads, n, head_dim)
        past = 0
        if cache is not None:
            past = cache.length
            k, v = cache.store(layer, k, v)
        mask, is_causal = None, False
        if causal and past == 0:
            is_causal = x.shape[1] > 1
        elif causal and x.shape[1] > 1:
            # New positions see all cached ones and the new ones up to themselves.
            q_pos = torch.arange(past, past + x.shape[1], device=x.device)
            mask = torch.arange(k.shape[-2], device=x.device)[None, :] <= q_pos[:, None]
        return self._output(q, k, v, mask, is_causal)


class CrossAttention(_Attention):
    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__(dim, heads, dropout)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        q = _split_heads(self.q(x), self.heads)
        k, v = (_split_heads(t, self.heads) for t in self.kv(memory).chunk(2, dim=-1))
        return self._output(q, k, v, None, False)


class FeedForward(nn.Module):
    def __init__(self, dim: int, p: float, expansion: int = 4) -> None:
        super().__init__()
        self.p = p
        self.fc1 = nn.Linear(dim, expansion * dim)
        self.fc2 = nn.Linear(expansion * dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(dropout(F.gelu(self.fc1(x)), self.p, self.training))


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
        self.drop = Dropout(dropout)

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
    """A stack of `TransformerBlock`s, followed by a final LayerNorm unless `final_norm` is
    off."""

    def __init__(
        self,
        dim: int,
        layers: int,
        heads: int,
        dropout: float,
        causal: bool,
        cross_attention: bool = False,
        final_norm: bool = True,
    ) -> None:
        super().__init__()
        self.causal = causal
        self.blocks = nn.ModuleList(
            TransformerBlock(dim, heads, dropout, cross_attention) for _ in range(layers)
        )
        self.norm: nn.Module = nn.LayerNorm(dim) if final_norm else nn.Identity()

    def new_cache(self, capacity: int) -> KVCache:
        return KVCache(len(self.blocks), capacity)

    def forward(
        self, x: Tensor, memory: Tensor | None = None, cache: KVCache | None = None
    ) -> Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x, self.causal, memory, cache, i)
        if cache is not None:
            cache.length += x.shape[1]
        return self.norm(x)
