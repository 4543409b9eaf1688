"""Seeded categorical sampling."""

from __future__ import annotations

import torch
from torch import Tensor


def sample_categorical(logits: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One index per row of (..., K) logits, drawn by inverse CDF from one uniform per row:
    the distribution of `torch.multinomial` at a fraction of its per-call cost, and
    reproducible from `generator`."""
    cdf = logits.float().softmax(-1).cumsum(-1)
    u = torch.rand(*cdf.shape[:-1], 1, generator=generator, device=cdf.device)
    return (cdf <= u * cdf[..., -1:]).sum(-1).clamp_max(cdf.shape[-1] - 1)
