"""The settings of a training stage and of an evaluation: plain dataclasses, saved with
every run (train_config.json, eval_info.json).

A leaf module without torch: the CLI builds its options from these defaults and still
starts instantly.
"""

from __future__ import annotations

from dataclasses import dataclass

# Weights a policy can act with (`Policy.for_inference`): fp32 is exact, the others faster.
INFERENCE_PRECISIONS = ("fp32", "bf16", "int8")


@dataclass
class TrainConfig:
    # The authors' values: 100 epochs, batch 128, AdamW 1e-4 (wd 1e-4), cosine to 1e-5, clip 100.
    steps: int = 10_000  # ignored when `epochs` is given
    epochs: int | None = None  # passes over the dataset's windows
    batch_size: int = 128
    lr: float = 1e-4
    min_lr: float = 1e-5
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    grad_clip: float = 100.0
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 1_000
    keep_checkpoints: int = 2
    # Instead: this many evenly spaced checkpoints, all kept (the paper's few-shot reporting
    # takes the best of 10).
    num_checkpoints: int | None = None
    # auto: bf16 autocast where the hardware runs it fast (CPUs with AMX or AVX-512 bf16, GPUs
    # with bf16), fp32 elsewhere | no | bf16 | fp16 (fp16 with loss scaling; GPUs)
    mixed_precision: str = "auto"
    gradient_accumulation: int = 1  # micro-batches per optimizer step and process
    # Colour jitter + random shift of camera observations (skillquest.data.augmentation);
    # no effect on policies without cameras.
    augmentation: bool = True

    def __post_init__(self) -> None:
        positive = ["batch_size", "log_every", "checkpoint_every", "keep_checkpoints"]
        positive += ["gradient_accumulation"] + (["epochs"] if self.epochs is not None else [])
        positive += ["steps"] if self.epochs is None else []
        for name in positive:
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"TrainConfig.{name} must be at least 1, got {value}")
        if self.num_checkpoints is not None and self.num_checkpoints < 1:
            raise ValueError("TrainConfig.num_checkpoints must be at least 1")
        if not (self.lr > 0 and self.grad_clip > 0 and self.warmup_steps >= 0):
            raise ValueError("TrainConfig: need lr > 0, grad_clip > 0 and warmup_steps >= 0")


@dataclass
class EvalConfig:
    episodes: int = 50  # per task (the paper: 50)
    seed: int = 1  # MetaWorld layouts (LIBERO starts from its shipped initial states)
    max_steps: int | None = None  # None: the suite's (MetaWorld 500, LIBERO 600)
    envs_per_task: int = 10  # episodes of a task that run at the same time
    max_envs: int = 50  # envs alive at once, over all tasks (memory: LIBERO envs are big)
    videos: int = 0  # mp4 of the first episodes per task, when the policy sees a camera
    # The envs in `env_groups` groups stepped in turn. env_workers 0: in this process; 1: in
    # a worker process, one group's env steps overlapping the policy's call for the next
    # (same episodes as 0); N > 1: N workers, each stepping a share of the tasks on its own
    # core (other episodes: results depend on N, and the eval folder says N). Default 2:
    # 1.4-1.6x the env steps/s of one process on two cores (benchmarks/eval_speed.py).
    env_groups: int = 1
    env_workers: int = 2
    # Weights the policy acts with: fp32 (exact), bf16 or int8 (Policy.for_inference).
    inference_precision: str = "fp32"
    # Data without a simulator (LeRobot datasets): action error on this many windows per task.
    windows: int = 256

    def __post_init__(self) -> None:
        for name in ("episodes", "envs_per_task", "max_envs", "env_groups", "windows"):
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"EvalConfig.{name} must be at least 1, got {value}")
        if self.env_workers < 0 or self.videos < 0:
            raise ValueError("EvalConfig: env_workers and videos must be at least 0")
        if self.inference_precision not in INFERENCE_PRECISIONS:
            raise ValueError(
                f"EvalConfig.inference_precision must be one of {INFERENCE_PRECISIONS}, "
                f"got {self.inference_precision!r}"
            )
