"""The interface every policy shares, and receding-horizon execution of action chunks.

    forward(batch) -> (loss, metrics)        training, for the policy's current stage
    predict_action_chunk(batch) -> (B, T, A) one planned chunk per batch row
    select_action(batch) -> (B, A)           receding horizon: replan every T_a steps
    reset()                                  forget the queued actions (new episodes)

The batch is a dict of tensors: `obs` (a dict per key, (B, h, ...)), `actions` (B, T, A),
`action_is_pad` (B, T), `task_id` (B,), optionally `task_emb` (B, E).
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn
from torch.ao.quantization import quantize_dynamic

from skillquest.configs import INFERENCE_PRECISIONS
from skillquest.nn import Transformer
from skillquest.serialization import PretrainedMixin

Batch = Mapping[str, Any]


@dataclass(kw_only=True)
class ActionRange:
    """Per-dimension range of the training data's actions (every policy's config has it).
    Unset (MetaWorld, LIBERO: actions already in [-1, 1]) the policy learns the actions as
    they are; set (`Policy.set_action_range`) it learns them scaled to [-1, 1], the range
    QueST's FSQ and the baselines' squashed heads assume, and acts in the data's units."""

    action_min: tuple[float, ...] | None = None
    action_max: tuple[float, ...] | None = None


@dataclass
class PolicyInputs(ActionRange):
    """The fields every baseline's config starts with: what it acts on and how the task
    is given (`num_tasks` for a learned embedding per task id, or `task_emb_dim`)."""

    action_dim: int
    obs_shapes: dict[str, tuple[int, ...]]
    num_tasks: int | None = None
    task_emb_dim: int | None = None

    def __post_init__(self) -> None:
        self.obs_shapes = {k: tuple(v) for k, v in self.obs_shapes.items()}
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be positive, got {self.action_dim}")
        if (self.num_tasks is None) == (self.task_emb_dim is None):
            raise ValueError("give exactly one of num_tasks (task ids) or task_emb_dim")


@contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Run `module` without dropout noise or codebook updates, then restore its mode."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


def select_rows(batch: Batch, rows: Tensor | slice) -> dict[str, Any]:
    """The batch restricted to `rows` (a bool mask, indices or a slice), nested dicts
    included."""
    return {
        k: select_rows(v, rows) if isinstance(v, Mapping) else v[rows] for k, v in batch.items()
    }


def first_tensor(batch: Batch) -> Tensor:
    for value in batch.values():
        found = first_tensor(value) if isinstance(value, Mapping) else value
        if isinstance(found, Tensor):
            return found
    raise ValueError("the batch holds no tensors")


class Policy(PretrainedMixin, nn.Module, ABC):
    """Base class: subclasses implement `forward`, `predict_action_chunk` and say how many
    actions of each chunk are executed (`execution_horizon`) and how many future actions
    (`sequence_length`) and past observations (`config.obs_history`) a sample holds.

    Training runs `training_stages` in order, each after `set_stage(stage)`; few-shot
    fine-tuning runs `finetune_stage`. A single-stage policy keeps the defaults."""

    training_stages: ClassVar[tuple[str, ...]] = ("train",)
    finetune_stage: ClassVar[str] = "train"
    config: Any  # a dataclass with obs_shapes and obs_history
    obs_encoder: nn.Module  # skillquest.nn.ObservationEncoder

    def __init__(self) -> None:
        super().__init__()
        self._queue: Tensor | None = None  # (B, T_a, A): the actions planned per row
        self._next: Tensor | None = None  # (B,): index of each row's next queued action

    @property
    def sequence_length(self) -> int:
        """Future actions per training sample (the dataset's T)."""
        return 1

    def encode_obs(self, batch: Batch, encoder: nn.Module | None = None) -> Tensor:
        """(B, h, D) embeddings of the batch's observations by the policy's `obs_encoder`
        (or `encoder`)."""
        emb = (encoder or self.obs_encoder)(batch["obs"])
        if emb.shape[1] != self.config.obs_history:
            raise ValueError(
                f"observations must hold obs_history={self.config.obs_history} steps, "
                f"got {emb.shape[1]}"
            )
        return emb

    def set_obs_stats(self, stats: dict) -> None:
        """Normalization statistics of the low-dimensional observations, from the data."""
        self.obs_encoder.set_stats(stats)

    def frozen_targets(self, batch: Batch) -> dict[str, Tensor]:
        """Training targets of the current stage that only frozen weights compute (QueST's
        skill tokens for the prior): the trainer computes them once for every window and
        passes them in each batch under the same keys. None by default."""
        return {}

    def frozen_targets_fingerprint(self) -> str | None:
        """A digest of the weights `frozen_targets` depends on; None: no such targets."""
        return None

    @property
    def observes(self) -> bool:
        """Whether the current stage's `forward` looks at the observations; the trainer
        augments camera images only when it does (not in QueST's tokenizer stage)."""
        return True

    def after_optimizer_step(self) -> None:
        """Called by the trainer after every optimizer step (e.g. to update an EMA)."""

    def set_stage(self, stage: str) -> None:
        if stage not in (*self.training_stages, self.finetune_stage):
            raise ValueError(f"{type(self).__name__} has no stage {stage!r}")

    def for_inference(self, precision: str = "fp32") -> Policy:
        """The policy to act with at `precision`: fp32 is this policy; bf16 a copy with
        bfloat16 weights (inputs are cast where they enter); int8 a copy whose transformer
        layers have int8 weights, activations quantized per call (PyTorch's dynamic
        quantization; the matrix-vector products of batch-1 decoding stream 4x fewer bytes).
        Neither copy can be trained; task success of each is checked against fp32 in
        docs/results.md."""
        if precision not in INFERENCE_PRECISIONS:
            raise ValueError(
                f"inference precision must be one of {INFERENCE_PRECISIONS}, got {precision!r}"
            )
        if precision == "fp32":
            return self
        policy = copy.deepcopy(self).eval().requires_grad_(False)
        if precision == "bf16":
            return policy.to(torch.bfloat16)
        for parent in list(policy.modules()):
            for name, child in parent.named_children():
                if isinstance(child, Transformer):
                    setattr(parent, name, quantize_dynamic(child, {nn.Linear}, torch.qint8))
        return policy

    @property
    def execution_horizon(self) -> int:
        """T_a: actions executed from each chunk before replanning (the config's field)."""
        return self.config.execution_horizon

    @abstractmethod
    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]: ...

    @abstractmethod
    def predict_chunk(self, batch: Batch, *args: Any, **kwargs: Any) -> Tensor:
        """(B, T, A) actions in the policy's own units (scaled to [-1, 1] when the config
        has an action range): what each policy implements."""

    def predict_action_chunk(self, batch: Batch, *args: Any, **kwargs: Any) -> Tensor:
        """(B, T, A) actions in the data's units: `predict_chunk`, unnormalized."""
        return self.unnormalize_actions(self.predict_chunk(batch, *args, **kwargs))

    def plan_actions(self, batch: Batch) -> Tensor:
        """The T_a actions to execute from a fresh chunk, (B, T_a, A), in the policy's own
        units. Policies that can compute only those (e.g. with a causal decoder) override
        this."""
        return self.predict_chunk(batch)[:, : self.execution_horizon]

    def set_action_range(self, low: Sequence[float], high: Sequence[float]) -> None:
        """Learn actions scaled from the data's [low, high] per dimension to [-1, 1] (see
        `ActionRange`); saved with the config. Before training: the dataset's actions are
        normalized with `normalize_actions`."""
        if len(low) != len(high) or any(lo > hi for lo, hi in zip(low, high, strict=True)):
            raise ValueError(f"action range: need low <= high per dimension, got {low}, {high}")
        self.config.action_min = tuple(float(v) for v in low)
        self.config.action_max = tuple(float(v) for v in high)

    def _action_scale(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        c = self.config
        if len(c.action_min) != actions.shape[-1]:
            raise ValueError(
                f"the action range has {len(c.action_min)} dimensions, the actions "
                f"{actions.shape[-1]}"
            )
        low = torch.tensor(c.action_min, dtype=actions.dtype, device=actions.device)
        high = torch.tensor(c.action_max, dtype=actions.dtype, device=actions.device)
        return low, (high - low).clamp_min(1e-6)  # a constant dimension maps to -1

    def normalize_actions(self, actions: Tensor) -> Tensor:
        """Data units → the policy's ([-1, 1] over the action range); unchanged without one."""
        if self.config.action_min is None:
            return actions
        low, span = self._action_scale(actions)
        return 2 * (actions - low) / span - 1

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        """The inverse of `normalize_actions`."""
        if self.config.action_min is None:
            return actions
        low, span = self._action_scale(actions)
        return (actions + 1) / 2 * span + low

    def reset(self, rows: Tensor | None = None) -> None:
        """Drop the queued actions of all rows, or only of `rows` (bool mask or indices),
        e.g. the envs that just started a new episode."""
        if rows is None or self._next is None:
            self._queue = self._next = None
        else:
            self._next[rows] = self.execution_horizon

    def queue_state(self) -> tuple[Tensor | None, Tensor | None]:
        """The receding-horizon queue, to be put back by `set_queue_state`: lets one policy
        serve several batches of envs in turn, each with its own queue."""
        return self._queue, self._next

    def set_queue_state(self, state: tuple[Tensor | None, Tensor | None] | None) -> None:
        self._queue, self._next = state if state is not None else (None, None)

    @torch.no_grad()
    def select_action(self, batch: Batch, active: Tensor | None = None) -> Tensor:
        """One action per row; rows whose queue is empty get a new chunk, in one call.

        `active` (B,) bool: rows to serve; the others (finished episodes) are not replanned
        and their returned action is meaningless."""
        first = first_tensor(batch)
        b = first.shape[0]
        if self._next is not None and self._next.shape[0] != b:
            raise ValueError(
                f"select_action got a batch of {b} rows while {self._next.shape[0]} are "
                "queued; call reset() when the number of environments changes"
            )
        if self._next is None:
            self._next = torch.full((b,), self.execution_horizon, dtype=torch.long)
        replan = self._next >= self.execution_horizon
        if active is not None:
            replan &= active.cpu()
        if replan.any():
            rows = replan.nonzero().squeeze(1)
            sub = batch if len(rows) == b else select_rows(batch, rows.to(first.device))
            chunk = self.unnormalize_actions(self.plan_actions(sub))
            if self._queue is None:
                self._queue = chunk.new_zeros(b, *chunk.shape[1:])
            self._queue[rows.to(chunk.device)] = chunk
            self._next[rows] = 0
        assert self._queue is not None
        index = self._next.clamp_max(self.execution_horizon - 1).to(self._queue.device)
        action = self._queue[torch.arange(b, device=self._queue.device), index]
        self._next += 1
        return action.float()  # fp32 for the env, whatever the weights' precision
