"""QuestConfig and its presets: `paper` (the appendix tables) and `small` (CPU minutes)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from skillquest.policies.base import ActionRange
from skillquest.serialization import config_from_dict, config_from_preset
from skillquest.tokenizer import TokenizerConfig

Stage = Literal["tokenizer", "prior", "finetune"]
STAGES: tuple[Stage, ...] = ("tokenizer", "prior", "finetune")


@dataclass
class QuestConfig(ActionRange):
    """Everything that defines a QueST policy; the defaults are the paper's.

    `obs_shapes` maps each observation key to its shape: (D,) for a low-dimensional vector,
    (C, H, W) for a camera. Give `num_tasks` for a learned embedding per task id, or
    `task_emb_dim` to project a given task embedding (e.g. a text encoder's).
    """

    tokenizer: TokenizerConfig
    obs_shapes: dict[str, tuple[int, ...]]
    num_tasks: int | None = None
    task_emb_dim: int | None = None
    stage: Stage = "tokenizer"
    # Skill prior (appendix, Table 'Stage 2').
    prior_dim: int = 384
    prior_layers: int = 6
    prior_heads: int = 6
    attn_dropout: float = 0.1
    embed_dropout: float = 0.1
    obs_history: int = 1  # h
    image_embed_dim: int = 256
    lowdim_embed_dim: int = 128
    lowdim_layers: int = 1
    # Inference.
    top_k: int = 5
    temperature: float = 1.0
    greedy: bool = False
    execution_horizon: int = 8  # T_a
    # Few-shot fine-tuning: NLL + decoder_loss_weight * L1(decode(sg(sampled tokens)), a).
    decoder_loss_weight: float = 10.0
    finetune_decoder: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.tokenizer, dict):
            self.tokenizer = config_from_dict(TokenizerConfig, self.tokenizer)
        self.obs_shapes = {k: tuple(v) for k, v in self.obs_shapes.items()}
        if self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {self.stage!r}")
        if (self.num_tasks is None) == (self.task_emb_dim is None):
            raise ValueError("give exactly one of num_tasks (task ids) or task_emb_dim")
        if not 1 <= self.execution_horizon <= self.tokenizer.sequence_length:
            raise ValueError(
                f"execution_horizon must be in [1, {self.tokenizer.sequence_length}] "
                f"(the chunk length), got {self.execution_horizon}"
            )
        if self.obs_history < 1:
            raise ValueError(f"obs_history must be at least 1, got {self.obs_history}")
        if self.top_k < 1 or self.temperature <= 0:
            raise ValueError(
                f"need top_k >= 1 and temperature > 0, got {self.top_k}, {self.temperature}"
            )


# Overrides of the paper defaults, per preset name.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "tokenizer": {
            "encoder_dim": 128,
            "decoder_dim": 128,
            "encoder_layers": 2,
            "decoder_layers": 2,
        },
        "prior_dim": 192,
        "prior_layers": 4,
        "prior_heads": 4,
        # No dropout in the prior: at CPU budgets (a few epochs) it only slows learning —
        # on ten hard MetaWorld tasks 66.6 % success without, 55.6 % with (docs/results.md).
        "attn_dropout": 0.0,
        "embed_dropout": 0.0,
        # Less sampling noise and replanning twice as often: 79.4 % against 68.8 % with the
        # paper's top-k 5 / T_a 8 on the same policy (prior 6,000 steps), no worse at 2,000
        # (67.4 against 66.6) — ten hard MetaWorld tasks, docs/results.md.
        "top_k": 2,
        "execution_horizon": 4,
        "image_embed_dim": 128,
        "lowdim_embed_dim": 64,
    },
}


def quest_config(
    preset: str,
    action_dim: int,
    obs_shapes: dict[str, tuple[int, ...]],
    **overrides: Any,
) -> QuestConfig:
    """A QuestConfig from a preset name, with any field overridden; `tokenizer` overrides
    are a dict of TokenizerConfig fields."""
    tokenizer = {
        "action_dim": action_dim,
        **PRESETS.get(preset, {}).get("tokenizer", {}),
        **overrides.pop("tokenizer", {}),
    }
    return config_from_preset(
        QuestConfig, PRESETS, preset, **overrides, tokenizer=tokenizer, obs_shapes=obs_shapes
    )
