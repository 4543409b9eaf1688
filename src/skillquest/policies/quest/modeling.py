"""QuestPolicy: the skill tokenizer (stage 1) + the skill prior (stage 2) + receding-horizon
execution, behind the interface every policy here shares."""

from __future__ import annotations

import hashlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest.nn import ObservationEncoder, TaskEncoder
from skillquest.policies.base import Batch, Policy, eval_mode
from skillquest.policies.quest.config import STAGES, QuestConfig, Stage
from skillquest.policies.quest.prior import SkillPrior
from skillquest.tokenizer import SkillTokenizer


class QuestPolicy(Policy):
    config_class = QuestConfig
    training_stages = ("tokenizer", "prior")
    finetune_stage = "finetune"

    def __init__(self, config: QuestConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.tokenizer = SkillTokenizer(c.tokenizer)
        self.obs_encoder = ObservationEncoder(
            c.obs_shapes, c.prior_dim, c.image_embed_dim, c.lowdim_embed_dim, c.lowdim_layers
        )
        self.task_encoder = TaskEncoder(c.prior_dim, c.num_tasks, c.task_emb_dim)
        self.prior = SkillPrior(
            self.tokenizer.codebook_size,
            self.tokenizer.num_tokens,
            c.prior_dim,
            c.prior_layers,
            c.prior_heads,
            c.attn_dropout,
            c.embed_dropout,
        )
        # The observation-conditioned decoder ablation: observation embeddings join the
        # memory the decoder cross-attends to, at the decoder's width.
        self.decoder_obs_proj: nn.Module | None = None
        if c.tokenizer.obs_conditioned_decoder:
            self.decoder_obs_proj = nn.Linear(c.prior_dim, c.tokenizer.decoder_dim)
        self.set_stage(c.stage)

    @property
    def sequence_length(self) -> int:
        return self.config.tokenizer.sequence_length

    @property
    def observes(self) -> bool:
        # The tokenizer stage learns from actions alone, unless the decoder sees observations.
        return self.config.stage != "tokenizer" or self.decoder_obs_proj is not None

    # ---- stages --------------------------------------------------------------------------
    def set_stage(self, stage: Stage) -> None:  # type: ignore[override]
        """Choose what `forward` trains and freeze everything else.

        tokenizer: the autoencoder (and observation encoders when the decoder uses them);
        prior: the prior and the observation/task encoders, the tokenizer frozen;
        finetune: as prior, plus the tokenizer's decoder unless `finetune_decoder` is off.
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        self.config.stage = stage
        obs_conditioned = self.decoder_obs_proj is not None
        trainable = {
            "tokenizer": {"tokenizer"}
            | ({"obs_encoder", "decoder_obs_proj"} if obs_conditioned else set()),
            "prior": {"prior", "obs_encoder", "task_encoder"},
            "finetune": {"prior", "obs_encoder", "task_encoder"},
        }[stage]
        for name, child in self.named_children():
            child.requires_grad_(name in trainable)
        if stage == "finetune" and self.config.finetune_decoder:
            t = self.tokenizer
            for part in (t.code_proj, t.decoder, t.action_head):
                part.requires_grad_(True)
            if self.decoder_obs_proj is not None:
                self.decoder_obs_proj.requires_grad_(True)

    # ---- pieces --------------------------------------------------------------------------
    def context(self, obs_emb: Tensor, batch: Batch) -> Tensor:
        """The prior's prefix: [task embedding, observation embeddings], (B, 1 + h, D)."""
        return torch.cat([self.task_encoder(batch)[:, None], obs_emb], dim=1)

    def decoder_obs(self, obs_emb: Tensor) -> Tensor | None:
        return None if self.decoder_obs_proj is None else self.decoder_obs_proj(obs_emb)

    def target_tokens(self, actions: Tensor) -> Tensor:
        """Skill tokens of the demonstrated actions from the frozen tokenizer, in eval mode so
        that dropout noise never reaches the prior's targets."""
        with torch.no_grad(), eval_mode(self.tokenizer):
            return self.tokenizer.encode(actions)

    def frozen_targets(self, batch: Batch) -> dict[str, Tensor]:
        if self.config.stage == "tokenizer":
            return {}
        return {"target_tokens": self.target_tokens(batch["actions"])}

    def frozen_targets_fingerprint(self) -> str | None:
        """The encoder's weights (frozen in the prior and few-shot stages): its tokens are
        the prior's targets."""
        if self.config.stage == "tokenizer":
            return None
        digest = hashlib.sha256()
        for name, tensor in self.tokenizer.state_dict().items():
            if not name.startswith(("code_proj", "decoder", "action_head", "queries")):
                digest.update(name.encode())
                digest.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy())
        return digest.hexdigest()

    # ---- training ------------------------------------------------------------------------
    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        actions = batch["actions"]
        stage = self.config.stage
        if stage == "tokenizer":
            obs_emb = self.encode_obs(batch) if self.decoder_obs_proj is not None else None
            out = self.tokenizer(
                actions, self.decoder_obs(obs_emb) if obs_emb is not None else None
            )
            return out.loss, out.metrics

        tokens = batch["target_tokens"] if "target_tokens" in batch else self.target_tokens(actions)
        obs_emb = self.encode_obs(batch)
        logits = self.prior(self.context(obs_emb, batch), tokens)
        nll = self.prior.nll(logits, tokens)
        with torch.no_grad():
            accuracy = (logits.argmax(-1) == tokens).float().mean().item()
        metrics = {"nll": nll.item(), "token_accuracy": accuracy}
        loss = nll
        if stage == "finetune" and self.config.decoder_loss_weight > 0:
            with torch.no_grad():  # stop-gradient: decode tokens sampled from the prior
                probs = logits.detach().softmax(-1)
                sampled = torch.multinomial(probs.flatten(0, 1), 1).view(tokens.shape)
            decoded = self.tokenizer.decode(sampled, self.decoder_obs(obs_emb))
            l1 = F.l1_loss(decoded, actions)
            loss = nll + self.config.decoder_loss_weight * l1
            metrics["decoder_l1"] = l1.item()
        metrics["loss"] = loss.item()
        return loss, metrics

    # ---- inference -----------------------------------------------------------------------
    @torch.no_grad()
    def sample_tokens(
        self, batch: Batch, generator: torch.Generator | None = None, use_cache: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Skill tokens (B, n) sampled from the prior, their logits (B, n, V) and the
        observation embeddings they were conditioned on."""
        obs_emb = self.encode_obs(batch)
        c = self.config
        tokens, logits = self.prior.sample(
            self.context(obs_emb, batch), c.top_k, c.temperature, c.greedy, generator, use_cache
        )
        return tokens, logits, obs_emb

    @torch.no_grad()
    def predict_chunk(
        self, batch: Batch, generator: torch.Generator | None = None, steps: int | None = None
    ) -> Tensor:
        """Sample skill tokens and decode them: (B, T, A), or the first `steps` actions."""
        tokens, _, obs_emb = self.sample_tokens(batch, generator)
        return self.tokenizer.decode(tokens, self.decoder_obs(obs_emb), steps)

    def plan_actions(self, batch: Batch) -> Tensor:
        # The causal decoder gives the first T_a actions without decoding the other T - T_a.
        return self.predict_chunk(batch, steps=self.execution_horizon)
