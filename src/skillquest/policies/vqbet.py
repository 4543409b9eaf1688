"""VQ-BeT (Lee et al. 2024) as the QueST paper runs it, with the task embedding where the
original used a goal image. Two phases:

    vq:  action chunk (5 steps) → MLP → residual VQ (2 quantizers × 32 codes) → MLP → chunk
         (L1 reconstruction + commitment loss)
    gpt: [task, 10 observation embeddings] → causal GPT (6 layers, 6 heads, 120 wide) →
         primary/secondary code heads (focal loss, γ = 2, secondary weight 0.5) and an offset
         head (the chunk's residual after decoding the codes, L1, weight 100)

At inference the codes are sampled, decoded, the offset of the sampled codes added, and the
first 2 of the 5 actions executed. Observation and task encoders are QueST's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from vector_quantize_pytorch import ResidualVQ

from skillquest.nn import ObservationEncoder, TaskEncoder, Transformer, sinusoidal_positions
from skillquest.nn.sampling import sample_categorical
from skillquest.policies.base import Batch, Policy, PolicyInputs, eval_mode
from skillquest.serialization import config_from_preset


@dataclass
class VQBeTConfig(PolicyInputs):
    """Defaults: the authors' VQ-BeT settings for the QueST paper."""

    stage: Literal["vq", "gpt"] = "vq"
    obs_history: int = 10
    chunk_size: int = 5
    execution_horizon: int = 2
    vq_latent_dim: int = 512
    vq_hidden: int = 128
    vq_layers: int = 1
    vq_groups: int = 2  # residual quantizers
    vq_codes: int = 32  # codes per quantizer
    vq_commitment_weight: float = 1.0
    gpt_dim: int = 120
    gpt_layers: int = 6
    gpt_heads: int = 6
    gpt_out_dim: int = 256
    dropout: float = 0.1
    focal_gamma: float = 2.0
    secondary_code_weight: float = 0.5
    offset_weight: float = 100.0
    greedy: bool = False  # the most likely codes instead of sampled ones
    image_embed_dim: int = 256
    lowdim_embed_dim: int = 128

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.stage not in ("vq", "gpt"):
            raise ValueError(f"stage must be 'vq' or 'gpt', got {self.stage!r}")
        if not 1 <= self.execution_horizon <= self.chunk_size:
            raise ValueError(f"execution_horizon must be in [1, chunk_size={self.chunk_size}]")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "vq_latent_dim": 128,
        "gpt_layers": 4,
        "gpt_heads": 4,
        "gpt_dim": 96,
        "gpt_out_dim": 128,
        "image_embed_dim": 128,
        "lowdim_embed_dim": 64,
    },
}


def vqbet_config(
    preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **overrides: Any
) -> VQBeTConfig:
    return config_from_preset(
        VQBeTConfig, PRESETS, preset, **overrides, action_dim=action_dim, obs_shapes=obs_shapes
    )


def mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    modules: list[nn.Module] = []
    for i in range(layers):
        modules += [nn.Linear(d_in if i == 0 else hidden, hidden), nn.ReLU()]
    return nn.Sequential(*modules, nn.Linear(hidden if layers else d_in, d_out))


def focal_loss(logits: Tensor, target: Tensor, gamma: float) -> Tensor:
    """-(1 - p_t)^γ log p_t, averaged (Lin et al. 2017)."""
    log_p = logits.log_softmax(-1).gather(-1, target[:, None]).squeeze(-1)
    return (-((1 - log_p.exp()) ** gamma) * log_p).mean()


class VQBeTPolicy(Policy):
    config_class = VQBeTConfig
    training_stages = ("vq", "gpt")
    finetune_stage = "gpt"

    def __init__(self, config: VQBeTConfig) -> None:
        super().__init__()
        self.config = c = config
        flat = c.chunk_size * c.action_dim
        self.action_encoder = mlp(flat, c.vq_hidden, c.vq_latent_dim, c.vq_layers)
        self.rvq = ResidualVQ(
            dim=c.vq_latent_dim,
            num_quantizers=c.vq_groups,
            codebook_size=c.vq_codes,
            commitment_weight=c.vq_commitment_weight,
        )
        self.action_decoder = mlp(c.vq_latent_dim, c.vq_hidden, flat, c.vq_layers)
        self.obs_encoder = ObservationEncoder(
            c.obs_shapes, c.gpt_dim, c.image_embed_dim, c.lowdim_embed_dim
        )
        self.task_encoder = TaskEncoder(c.gpt_dim, c.num_tasks, c.task_emb_dim)
        self.register_buffer("positions", sinusoidal_positions(c.obs_history, c.gpt_dim), False)
        self.gpt = Transformer(c.gpt_dim, c.gpt_layers, c.gpt_heads, c.dropout, causal=True)
        self.gpt_out = nn.Linear(c.gpt_dim, c.gpt_out_dim)
        self.code_head = mlp(c.gpt_out_dim, 1024, c.vq_groups * c.vq_codes, 2)
        self.offset_head = mlp(c.gpt_out_dim, 1024, c.vq_groups * c.vq_codes * flat, 2)
        self.set_stage(c.stage)

    @property
    def sequence_length(self) -> int:
        return self.config.chunk_size

    def set_stage(self, stage: str) -> None:
        super().set_stage(stage)
        self.config.stage = stage  # type: ignore[assignment]
        vq = {"action_encoder", "rvq", "action_decoder"}
        for name, child in self.named_children():
            child.requires_grad_((name in vq) == (stage == "vq"))

    # ---- phase 1: the residual VQ over action chunks ---------------------------------------
    def quantize(self, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Chunks (B, T, A) → (quantized latents (B, D), codes (B, G), commitment loss)."""
        latent = self.action_encoder(actions.flatten(1))[:, None]
        quantized, codes, commitment = self.rvq(latent)
        return quantized[:, 0], codes[:, 0], commitment.sum()

    def decode_codes(self, codes: Tensor) -> Tensor:
        """Codes (B, G) → chunks (B, T, A)."""
        latent = self.rvq.get_output_from_indices(codes[:, None])[:, 0]
        return self.action_decoder(latent).view(-1, self.config.chunk_size, self.config.action_dim)

    # ---- phase 2: the GPT over observations ------------------------------------------------
    def heads(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """Code logits (B, G, C) and offsets (B, G, C, T*A) for the current step."""
        c = self.config
        tokens = torch.cat(
            [self.task_encoder(batch)[:, None], self.encode_obs(batch) + self.positions], dim=1
        )
        h = self.gpt_out(self.gpt(tokens)[:, -1])
        logits = self.code_head(h).view(-1, c.vq_groups, c.vq_codes)
        offsets = self.offset_head(h).view(-1, c.vq_groups, c.vq_codes, c.chunk_size * c.action_dim)
        return logits, offsets

    def chunk(self, codes: Tensor, offsets: Tensor) -> Tensor:
        """Decoded codes plus the offsets predicted for those codes: (B, T, A)."""
        decoded = self.decode_codes(codes)
        index = codes[:, :, None, None].expand(-1, -1, 1, offsets.shape[-1])
        return decoded + offsets.gather(2, index).sum(1).view_as(decoded)

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        c = self.config
        actions = batch["actions"]
        if actions.ndim != 3 or actions.shape[1:] != (c.chunk_size, c.action_dim):
            raise ValueError(
                f"actions must be (B, {c.chunk_size}, {c.action_dim}), got {tuple(actions.shape)}"
            )
        if c.stage == "vq":
            quantized, _, commitment = self.quantize(actions)
            recon = self.action_decoder(quantized).view_as(actions)
            l1 = F.l1_loss(recon, actions)
            loss = l1 + commitment
            return loss, {
                "loss": loss.item(),
                "recon_l1": l1.item(),
                "commitment": commitment.item(),
            }
        with torch.no_grad(), eval_mode(self.rvq):  # no codebook updates in the GPT phase
            codes = self.quantize(actions)[1]
        logits, offsets = self.heads(batch)
        primary = focal_loss(logits[:, 0], codes[:, 0], c.focal_gamma)
        secondary = sum(
            (focal_loss(logits[:, g], codes[:, g], c.focal_gamma) for g in range(1, c.vq_groups)),
            start=torch.zeros(()),
        )
        offset_l1 = F.l1_loss(self.chunk(codes, offsets), actions)
        loss = primary + c.secondary_code_weight * secondary + c.offset_weight * offset_l1
        metrics = {
            "primary_code": primary.item(),
            "secondary_code": float(secondary.detach()),
            "offset_l1": offset_l1.item(),
            "loss": loss.item(),
        }
        return loss, metrics

    @torch.no_grad()
    def predict_chunk(self, batch: Batch, generator: torch.Generator | None = None) -> Tensor:
        """Sampled (or, greedy, the most likely) codes, decoded, plus their offsets."""
        logits, offsets = self.heads(batch)
        greedy = self.config.greedy
        codes = logits.argmax(-1) if greedy else sample_categorical(logits, generator)
        return self.chunk(codes, offsets)
