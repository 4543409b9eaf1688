"""ResNet-T, the BC transformer of the LIBERO paper, as the QueST paper runs it: a causal
transformer over the last h = 10 observation embeddings (after a task token), a Gaussian-
mixture head on the last step, trained by negative log-likelihood, one action per step.

Observation and task encoders are QueST's (the paper gives every baseline the same ones).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest.nn import ObservationEncoder, TaskEncoder, Transformer, sinusoidal_positions
from skillquest.nn.sampling import sample_categorical
from skillquest.policies.base import Batch, Policy, PolicyInputs
from skillquest.serialization import config_from_preset


@dataclass
class ResNetTConfig(PolicyInputs):
    """Defaults: the QueST paper's tuned ResNet-T (trunk 256 wide x 6 layers) and the
    authors' GMM head (5 modes, min std 1e-4, softplus, 2 hidden layers of 1024)."""

    obs_history: int = 10
    dim: int = 256
    layers: int = 6
    heads: int = 4
    dropout: float = 0.1
    image_embed_dim: int = 256
    lowdim_embed_dim: int = 128
    gmm_modes: int = 5
    gmm_min_std: float = 1e-4
    gmm_hidden: int = 1024
    gmm_layers: int = 2
    greedy: bool = False  # the mean of the most likely mode instead of a sample

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.obs_history < 1 or self.gmm_modes < 1 or self.gmm_min_std <= 0:
            raise ValueError("need obs_history >= 1, gmm_modes >= 1 and gmm_min_std > 0")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "dim": 128,
        "layers": 3,
        "gmm_hidden": 256,
        "image_embed_dim": 128,
        "lowdim_embed_dim": 64,
    },
}


def resnet_t_config(
    preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **overrides: Any
) -> ResNetTConfig:
    return config_from_preset(
        ResNetTConfig, PRESETS, preset, **overrides, action_dim=action_dim, obs_shapes=obs_shapes
    )


class GMMHead(nn.Module):
    """Features → a mixture of `modes` diagonal Gaussians over actions (tanh-squashed means,
    softplus standard deviations plus a floor)."""

    def __init__(
        self, dim: int, action_dim: int, modes: int, min_std: float, hidden: int, layers: int
    ) -> None:
        super().__init__()
        self.modes, self.action_dim, self.min_std = modes, action_dim, min_std
        sizes = [dim] + [hidden] * layers
        mlp: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            mlp += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*mlp)
        self.out = nn.Linear(sizes[-1], modes * (2 * action_dim + 1))

    def forward(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """→ mode logits (B, K), means (B, K, A), standard deviations (B, K, A)."""
        out = self.out(self.mlp(h))
        k, a = self.modes, self.action_dim
        logits = out[:, :k]
        means, raw_std = out[:, k:].view(-1, k, 2, a).unbind(2)
        return logits, torch.tanh(means), F.softplus(raw_std) + self.min_std

    def log_prob(self, h: Tensor, action: Tensor) -> Tensor:
        logits, means, stds = self(h)
        z = (action[:, None] - means) / stds
        per_mode = (-0.5 * z.square() - stds.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        return torch.logsumexp(logits.log_softmax(-1) + per_mode, dim=-1)

    def sample(self, h: Tensor, greedy: bool, generator: torch.Generator | None) -> Tensor:
        logits, means, stds = self(h)
        rows = torch.arange(h.shape[0], device=h.device)
        if greedy:
            return means[rows, logits.argmax(-1)]
        mode = sample_categorical(logits, generator)
        noise = torch.randn(means.shape[0], self.action_dim, generator=generator, device=h.device)
        return means[rows, mode] + stds[rows, mode] * noise.to(means.dtype)


class ResNetTPolicy(Policy):
    config_class = ResNetTConfig

    def __init__(self, config: ResNetTConfig) -> None:
        super().__init__()
        self.config = c = config
        self.obs_encoder = ObservationEncoder(
            c.obs_shapes, c.dim, c.image_embed_dim, c.lowdim_embed_dim
        )
        self.task_encoder = TaskEncoder(c.dim, c.num_tasks, c.task_emb_dim)
        self.register_buffer("positions", sinusoidal_positions(c.obs_history, c.dim), False)
        self.trunk = Transformer(c.dim, c.layers, c.heads, c.dropout, causal=True)
        self.head = GMMHead(
            c.dim, c.action_dim, c.gmm_modes, c.gmm_min_std, c.gmm_hidden, c.gmm_layers
        )

    @property
    def execution_horizon(self) -> int:
        return 1

    def features(self, batch: Batch) -> Tensor:
        """Trunk output at the current (last) step, (B, dim)."""
        obs = self.encode_obs(batch)
        tokens = torch.cat([self.task_encoder(batch)[:, None], obs + self.positions], dim=1)
        return self.trunk(tokens)[:, -1]

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        actions = batch["actions"]
        if actions.ndim != 3 or actions.shape[-1] != self.config.action_dim:
            raise ValueError(
                f"actions must be (B, T, {self.config.action_dim}), got {tuple(actions.shape)}"
            )
        nll = -self.head.log_prob(self.features(batch), actions[:, 0]).mean()
        return nll, {"loss": nll.item(), "nll": nll.item()}

    @torch.no_grad()
    def predict_chunk(self, batch: Batch, generator: torch.Generator | None = None) -> Tensor:
        """One action per row, (B, 1, A)."""
        action = self.head.sample(self.features(batch), self.config.greedy, generator)
        return action[:, None]
