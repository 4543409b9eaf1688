"""Stage 1 — the skill tokenizer: a causal autoencoder that turns T actions into n = T/F
discrete skill tokens and back.

    actions (B, T, A) → linear → causal strided Conv1d (÷F) → causal self-attention → FSQ
        → skill tokens (B, n)
    skill tokens → decoder: T sinusoidal queries, causal self-attention, cross-attention to
        the n token embeddings → linear → actions (B, T, A)

Trained with the L1 reconstruction loss (plus the commitment loss for the VQ ablation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from vector_quantize_pytorch import FSQ, VectorQuantize

from skillquest.nn import TemporalConvStack, Transformer, sinusoidal_positions
from skillquest.serialization import PretrainedMixin

# FSQ levels for a target codebook size (the FSQ paper's recommendations), used by the
# codebook-size sensitivity study; 1024 → [8, 5, 5, 5] = 1000 codes is the paper's default.
FSQ_LEVELS: dict[int, tuple[int, ...]] = {
    16: (5, 3),
    64: (8, 8),
    256: (8, 6, 5),
    512: (8, 8, 8),
    1024: (8, 5, 5, 5),
    2048: (8, 8, 6, 5),
    4096: (7, 5, 5, 5, 5),
}

DOWNSAMPLE_FACTORS = (1, 2, 4, 8)


def conv_plan(downsample_factor: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Kernel sizes and strides of the encoder's convolutions for a downsampling factor F.

    F = 2^k gives k stride-2 layers and a stride-1 layer, kernels [5, 3, ...]: F=4 is the
    paper's [5, 3, 3] / [2, 2, 1]. F = 1 uses two stride-1 layers, kernels [3, 2].
    """
    if downsample_factor not in DOWNSAMPLE_FACTORS:
        raise ValueError(
            f"downsample_factor must be one of {DOWNSAMPLE_FACTORS}, got {downsample_factor}"
        )
    k = int(math.log2(downsample_factor))
    if k == 0:
        return (3, 2), (1, 1)
    return (5,) + (3,) * k, (2,) * k + (1,)


@dataclass
class TokenizerConfig:
    """Stage-1 hyperparameters; the defaults are the paper's (appendix, Table 'Stage 1')."""

    action_dim: int
    sequence_length: int = 32  # T
    downsample_factor: int = 4  # F: n = T / F skill tokens
    encoder_dim: int = 256
    decoder_dim: int = 256
    encoder_heads: int = 4
    encoder_layers: int = 2
    decoder_heads: int = 4
    decoder_layers: int = 4
    attn_dropout: float = 0.1
    conv_groups: int = 8
    quantizer: Literal["fsq", "vq"] = "fsq"
    codebook_size: int = 1024  # FSQ: looked up in FSQ_LEVELS unless fsq_levels is given
    fsq_levels: tuple[int, ...] | None = None
    vq_codebook_dim: int = 512
    vq_commitment_weight: float = 1.0
    decoder_type: Literal["cross_attention", "mirrored"] = "cross_attention"
    obs_conditioned_decoder: bool = False
    causal_encoder: bool = True
    causal_decoder: bool = True

    def __post_init__(self) -> None:
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be positive, got {self.action_dim}")
        conv_plan(self.downsample_factor)  # validates F
        if self.sequence_length % self.downsample_factor:
            raise ValueError(
                f"sequence_length {self.sequence_length} is not a multiple of "
                f"downsample_factor {self.downsample_factor}"
            )
        if self.quantizer not in ("fsq", "vq"):
            raise ValueError(f"quantizer must be 'fsq' or 'vq', got {self.quantizer!r}")
        if self.quantizer == "fsq" and self.fsq_levels is None:
            if self.codebook_size not in FSQ_LEVELS:
                raise ValueError(
                    f"no FSQ levels for codebook_size {self.codebook_size}: choose one of "
                    f"{sorted(FSQ_LEVELS)} or give fsq_levels"
                )
            self.fsq_levels = FSQ_LEVELS[self.codebook_size]
        if self.decoder_type not in ("cross_attention", "mirrored"):
            raise ValueError(
                f"decoder_type must be 'cross_attention' or 'mirrored', got {self.decoder_type!r}"
            )
        if self.decoder_type == "mirrored" and self.obs_conditioned_decoder:
            raise ValueError("the mirrored decoder cannot be observation-conditioned")
        if self.decoder_type == "mirrored" and self.decoder_dim != self.encoder_dim:
            raise ValueError("the mirrored decoder works at the encoder's width")

    @property
    def num_tokens(self) -> int:
        return self.sequence_length // self.downsample_factor


@dataclass
class TokenizerOutput:
    reconstruction: Tensor  # (B, T, A)
    tokens: Tensor  # (B, n)
    loss: Tensor
    metrics: dict[str, float] = field(default_factory=dict)


class SkillTokenizer(PretrainedMixin, nn.Module):
    config_class = TokenizerConfig

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        kernels, strides = conv_plan(c.downsample_factor)
        self.action_proj = nn.Linear(c.action_dim, c.encoder_dim)
        self.conv = TemporalConvStack(
            c.encoder_dim, kernels, strides, c.causal_encoder, groups=c.conv_groups
        )
        self.register_buffer(
            "token_positions", sinusoidal_positions(c.num_tokens, c.encoder_dim), False
        )
        # No LayerNorm between the encoder and FSQ, as the authors' nn.TransformerEncoder:
        # FSQ's own projection and tanh bound set the scale of the latents.
        self.encoder = Transformer(
            c.encoder_dim,
            c.encoder_layers,
            c.encoder_heads,
            c.attn_dropout,
            c.causal_encoder,
            final_norm=False,
        )
        self.quantizer: FSQ | VectorQuantize
        if c.quantizer == "fsq":
            assert c.fsq_levels is not None
            self.quantizer = FSQ(levels=list(c.fsq_levels), dim=c.encoder_dim)
        else:
            self.quantizer = VectorQuantize(
                dim=c.encoder_dim,
                codebook_size=c.codebook_size,
                codebook_dim=c.vq_codebook_dim,
                commitment_weight=c.vq_commitment_weight,
            )
        self.code_proj: nn.Module = (
            nn.Identity()
            if c.decoder_dim == c.encoder_dim
            else nn.Linear(c.encoder_dim, c.decoder_dim)
        )
        if c.decoder_type == "cross_attention":
            self.register_buffer(
                "queries", sinusoidal_positions(c.sequence_length, c.decoder_dim), False
            )
            self.decoder: nn.Module = Transformer(
                c.decoder_dim,
                c.decoder_layers,
                c.decoder_heads,
                c.attn_dropout,
                c.causal_decoder,
                cross_attention=True,
            )
        else:
            self.decoder = TemporalConvStack(
                c.decoder_dim,
                kernels[::-1],
                strides[::-1],
                c.causal_decoder,
                transposed=True,
                groups=c.conv_groups,
            )
        self.action_head = nn.Linear(c.decoder_dim, c.action_dim)

    @property
    def codebook_size(self) -> int:
        """Number of distinct skill tokens (1000 for FSQ levels [8, 5, 5, 5])."""
        if self.config.quantizer == "fsq":
            return math.prod(self.config.fsq_levels or ())
        return self.config.codebook_size

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    def token_receptive_field_end(self, i: int) -> int:
        """Last action step that token i sees with the causal encoder: F * (i + 1) - 1."""
        return self.config.downsample_factor * (i + 1) - 1

    def check_actions(self, actions: Tensor) -> None:
        c = self.config
        if not isinstance(actions, Tensor) or not actions.is_floating_point():
            got = actions.dtype if isinstance(actions, Tensor) else type(actions).__name__
            raise TypeError(f"actions must be a float tensor (B, T, A), got {got}")
        if actions.ndim != 3 or actions.shape[1:] != (c.sequence_length, c.action_dim):
            raise ValueError(
                f"actions must be (B, {c.sequence_length}, {c.action_dim}) "
                f"(sequence_length T, action_dim A), got {tuple(actions.shape)}"
            )
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or infinite values")

    def check_tokens(self, tokens: Tensor) -> None:
        if tokens.ndim != 2 or tokens.shape[1] != self.num_tokens or tokens.is_floating_point():
            raise ValueError(
                f"skill tokens must be an integer tensor (B, {self.num_tokens}), "
                f"got {tuple(tokens.shape)} {tokens.dtype}"
            )
        if tokens.numel() and (tokens.min() < 0 or tokens.max() >= self.codebook_size):
            raise ValueError(f"skill tokens must lie in [0, {self.codebook_size})")

    # ---- encoder -------------------------------------------------------------------------
    def encode_latents(self, actions: Tensor) -> Tensor:
        """Continuous encoder output before quantization, (B, n, encoder_dim)."""
        self.check_actions(actions)
        x = self.conv(self.action_proj(actions))
        return self.encoder(x + self.token_positions)

    def quantize(self, latents: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """→ (codes (B, n, encoder_dim), tokens (B, n), auxiliary loss).

        In the quantizer's own precision whatever autocast says: a bf16 input projection
        moves latents across FSQ's rounding boundaries, so tokens under bf16 training would
        differ from fp32 ones (vector-quantize-pytorch turns off CUDA autocast only)."""
        weight = next(self.quantizer.parameters(), None)
        with torch.autocast(latents.device.type, enabled=False):
            return self._quantize(latents.to(weight.dtype) if weight is not None else latents)

    def _quantize(self, latents: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if isinstance(self.quantizer, FSQ):
            codes, tokens = self.quantizer(latents)
            return codes, tokens.long(), latents.new_zeros(())
        codes, tokens, commitment = self.quantizer(latents)
        return codes, tokens.long(), commitment.sum()

    def encode(self, actions: Tensor) -> Tensor:
        """Actions (B, T, A) → skill tokens (B, n), int64."""
        return self.quantize(self.encode_latents(actions))[1]

    # ---- decoder -------------------------------------------------------------------------
    def tokens_to_codes(self, tokens: Tensor) -> Tensor:
        self.check_tokens(tokens)
        if isinstance(self.quantizer, FSQ):
            # A lookup in the FSQ grid, in the weights' dtype (FSQ's own indices_to_codes
            # returns float32 whatever the model's dtype).
            grid = self.quantizer.implicit_codebook.to(self.action_head.weight.dtype)
            return self.quantizer.project_out(grid[tokens])
        return self.quantizer.get_output_from_indices(tokens)

    def decode_codes(
        self, codes: Tensor, obs_emb: Tensor | None = None, steps: int | None = None
    ) -> Tensor:
        """Code embeddings (B, n, encoder_dim) → actions (B, steps, A).

        `steps` (default T) decodes only the first actions of the chunk; with the causal
        decoder they equal the first actions of a full decode, at a fraction of the cost.
        """
        c = self.config
        steps = c.sequence_length if steps is None else steps
        memory = self.code_proj(codes)
        if c.obs_conditioned_decoder:
            if obs_emb is None:
                raise ValueError(
                    "obs_conditioned_decoder: decode needs obs_emb (B, h, decoder_dim)"
                )
            memory = torch.cat([obs_emb, memory], dim=1)
        if c.decoder_type == "mirrored":
            return self.action_head(self.decoder(memory)[:, :steps])
        # Without the causal mask every query sees every other, so all T must run.
        n_queries = steps if c.causal_decoder else c.sequence_length
        queries = self.queries[:n_queries].expand(codes.shape[0], -1, -1)
        return self.action_head(self.decoder(queries, memory=memory)[:, :steps])

    def decode(
        self, tokens: Tensor, obs_emb: Tensor | None = None, steps: int | None = None
    ) -> Tensor:
        """Skill tokens (B, n) → actions (B, T, A) (or the first `steps` of them)."""
        return self.decode_codes(self.tokens_to_codes(tokens), obs_emb, steps)

    # ---- training ------------------------------------------------------------------------
    def forward(self, actions: Tensor, obs_emb: Tensor | None = None) -> TokenizerOutput:
        codes, tokens, aux_loss = self.quantize(self.encode_latents(actions))
        reconstruction = self.decode_codes(codes, obs_emb)
        recon_loss = F.l1_loss(reconstruction, actions)
        loss = recon_loss + aux_loss
        with torch.no_grad():
            usage = tokens.unique().numel() / self.codebook_size
            per_sequence = (tokens.sort(dim=1).values.diff(dim=1) != 0).sum(1) + 1
            metrics = {
                "loss": loss.item(),
                "recon_l1": recon_loss.item(),
                "aux_loss": aux_loss.item(),
                "codebook_usage": usage,
                "unique_codes_per_sequence": per_sequence.float().mean().item() / self.num_tokens,
            }
        return TokenizerOutput(reconstruction, tokens, loss, metrics)
