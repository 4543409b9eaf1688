"""ACT (Zhao et al. 2023), Action Chunking with Transformers, as the QueST paper runs it:
a conditional VAE whose encoder reads the demonstrated action chunk, and a transformer
encoder-decoder that maps [style latent, task, observations] to a chunk of 16 actions.

    training:  z ~ q(z | actions)  (CVAE encoder: 4 layers over [CLS, a_1 .. a_16])
               loss = L1(decoded chunk, actions; padding masked) + kl_weight * KL(q || N(0, I))
    inference: z = 0; execute the first T_a = 2 actions of each chunk, then replan

Observation and task encoders are QueST's (the paper gives every baseline the same ones).
Blocks are pre-norm (the authors' ACT is post-norm); widths and depths are theirs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from skillquest.nn import ObservationEncoder, TaskEncoder, Transformer, sinusoidal_positions
from skillquest.policies.base import Batch, Policy, PolicyInputs, first_tensor
from skillquest.serialization import config_from_preset


@dataclass
class ACTConfig(PolicyInputs):
    """Defaults: the QueST paper's ACT (hidden 256, 8 heads, 4 encoder / 7 decoder layers,
    CVAE encoder 4 layers, KL weight 10, chunk 16, execute 2)."""

    obs_history: int = 1
    chunk_size: int = 16
    execution_horizon: int = 2
    dim: int = 256
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 7
    cvae_layers: int = 4
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    image_embed_dim: int = 256
    lowdim_embed_dim: int = 128

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.execution_horizon <= self.chunk_size:
            raise ValueError(
                f"execution_horizon must be in [1, chunk_size={self.chunk_size}], "
                f"got {self.execution_horizon}"
            )


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "dim": 128,
        "heads": 4,
        "encoder_layers": 2,
        "decoder_layers": 3,
        "cvae_layers": 2,
        "image_embed_dim": 128,
        "lowdim_embed_dim": 64,
    },
}


def act_config(
    preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **overrides: Any
) -> ACTConfig:
    return config_from_preset(
        ACTConfig, PRESETS, preset, **overrides, action_dim=action_dim, obs_shapes=obs_shapes
    )


class ACTPolicy(Policy):
    config_class = ACTConfig

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        self.config = c = config
        self.obs_encoder = ObservationEncoder(
            c.obs_shapes, c.dim, c.image_embed_dim, c.lowdim_embed_dim
        )
        self.task_encoder = TaskEncoder(c.dim, c.num_tasks, c.task_emb_dim)
        # CVAE encoder: [CLS, actions] → (mean, log-variance) of the style latent.
        self.cls = nn.Parameter(torch.zeros(1, 1, c.dim))
        self.action_proj = nn.Linear(c.action_dim, c.dim)
        self.register_buffer(
            "chunk_positions", sinusoidal_positions(c.chunk_size + 1, c.dim), False
        )
        self.cvae = Transformer(c.dim, c.cvae_layers, c.heads, c.dropout, causal=False)
        self.latent_head = nn.Linear(c.dim, 2 * c.latent_dim)
        # Policy: [latent, task, observations] → memory; chunk queries cross-attend to it.
        self.latent_proj = nn.Linear(c.latent_dim, c.dim)
        self.context_positions = nn.Parameter(torch.zeros(1, 2 + c.obs_history, c.dim))
        self.encoder = Transformer(c.dim, c.encoder_layers, c.heads, c.dropout, causal=False)
        self.queries = nn.Parameter(torch.randn(1, c.chunk_size, c.dim) * 0.02)
        self.decoder = Transformer(
            c.dim, c.decoder_layers, c.heads, c.dropout, causal=False, cross_attention=True
        )
        self.action_head = nn.Linear(c.dim, c.action_dim)

    @property
    def sequence_length(self) -> int:
        return self.config.chunk_size

    def posterior(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log-variance) of q(z | actions), each (B, latent_dim)."""
        tokens = torch.cat(
            [self.cls.expand(actions.shape[0], -1, -1), self.action_proj(actions)], dim=1
        )
        h = self.cvae(tokens + self.chunk_positions)[:, 0]
        mean, log_var = self.latent_head(h).chunk(2, dim=-1)
        return mean, log_var

    def decode(self, batch: Batch, z: Tensor) -> Tensor:
        """Style latent (B, latent_dim) + observations + task → action chunk (B, T, A)."""
        context = torch.cat(
            [
                self.latent_proj(z)[:, None],
                self.task_encoder(batch)[:, None],
                self.encode_obs(batch),
            ],
            dim=1,
        )
        memory = self.encoder(context + self.context_positions)
        queries = self.queries.expand(z.shape[0], -1, -1)
        return self.action_head(self.decoder(queries, memory=memory))

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        c = self.config
        actions = batch["actions"]
        if actions.ndim != 3 or actions.shape[1:] != (c.chunk_size, c.action_dim):
            raise ValueError(
                f"actions must be (B, {c.chunk_size}, {c.action_dim}), got {tuple(actions.shape)}"
            )
        mean, log_var = self.posterior(actions)
        z = mean + torch.randn_like(mean) * (0.5 * log_var).exp()
        predicted = self.decode(batch, z)
        valid = ~batch.get("action_is_pad", torch.zeros(actions.shape[:2], dtype=torch.bool))
        error = (predicted - actions).abs().mean(-1)
        l1 = (error * valid).sum() / valid.sum().clamp_min(1)
        kl = (-0.5 * (1 + log_var - mean.square() - log_var.exp())).sum(-1).mean()
        loss = l1 + c.kl_weight * kl
        return loss, {"loss": loss.item(), "l1": l1.item(), "kl": kl.item()}

    @torch.no_grad()
    def predict_chunk(self, batch: Batch) -> Tensor:
        """The chunk for the prior's mean style, z = 0: (B, chunk_size, A)."""
        b = first_tensor(batch).shape[0]
        z = self.queries.new_zeros(b, self.config.latent_dim)
        return self.decode(batch, z)
