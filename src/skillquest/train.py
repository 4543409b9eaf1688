"""One trainer for every policy and stage: AdamW, warmup + cosine schedule, gradient
clipping, seeds, a progress bar, metrics to JSONL (and TensorBoard when installed), atomic
checkpoints every N steps and at the end, and exact resume.

A stage's folder:

    <stage_dir>/train_config.json
    <stage_dir>/metrics.jsonl
    <stage_dir>/checkpoints/step_000500/{config.json, model.safetensors, training_state.pt}

Batches are a function of (seed, step) and the torch RNG state is checkpointed, so a run
killed and resumed ends with the same weights as one that never stopped.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from skillquest.data.dataset import DemoDataset
from skillquest.policies.base import Policy
from skillquest.serialization import atomic_write_text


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


def batch_indices(num_samples: int, batch_size: int, seed: int, step: int) -> torch.Tensor:
    """Samples of one step: epoch-wise random permutations, a pure function of the step."""
    per_epoch = max(num_samples // batch_size, 1)
    epoch, position = divmod(step, per_epoch)
    perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed + 7919 * epoch))
    chosen = perm[position * batch_size : (position + 1) * batch_size]
    if len(chosen) < batch_size:  # fewer samples than a batch: draw with repetition
        chosen = perm[torch.arange(batch_size) % num_samples]
    return chosen


def lr_factor(step: int, config: TrainConfig) -> float:
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = (step - config.warmup_steps) / max(config.steps - config.warmup_steps, 1)
    floor = config.min_lr / config.lr
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def no_decay(name: str, param: torch.nn.Parameter) -> bool:
    """Biases, norms and embeddings are not weight-decayed."""
    return param.ndim < 2 or "norm" in name or "emb" in name


class Trainer:
    def __init__(
        self, policy: Policy, dataset: DemoDataset, config: TrainConfig, stage_dir: str | Path
    ) -> None:
        if config.epochs is not None:
            per_epoch = math.ceil(len(dataset) / config.batch_size)
            config = replace(config, steps=config.epochs * per_epoch)
        if config.num_checkpoints is not None:
            every = math.ceil(config.steps / config.num_checkpoints)
            config = replace(
                config, checkpoint_every=every, keep_checkpoints=config.num_checkpoints
            )
        self.policy, self.dataset, self.config = policy, dataset, config
        self.dir = Path(stage_dir)
        named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
        if not named:
            raise ValueError("the policy has no trainable parameters in this stage")
        self.params = [p for _, p in named]
        groups = [
            {"params": [p for n, p in named if not no_decay(n, p)]},
            {"params": [p for n, p in named if no_decay(n, p)], "weight_decay": 0.0},
        ]
        self.optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, config)
        )
        self.step = 0
        self.elapsed_s = 0.0  # training time over all sessions of this run, resumes included

    # ---- checkpoints ---------------------------------------------------------------------
    @property
    def checkpoint_dir(self) -> Path:
        return self.dir / "checkpoints"

    def latest_checkpoint(self) -> Path | None:
        found = sorted(self.checkpoint_dir.glob("step_*")) if self.checkpoint_dir.exists() else []
        return found[-1] if found else None

    def save_checkpoint(self) -> Path:
        """Write into a temporary folder, then rename: a crash never leaves half a checkpoint."""
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        final = self.checkpoint_dir / f"step_{self.step:07d}"
        tmp = Path(tempfile.mkdtemp(dir=self.checkpoint_dir, prefix=".tmp_"))
        try:
            self.policy.save_pretrained(tmp)
            state = {
                "step": self.step,
                "elapsed_s": self.elapsed_s,
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "torch_rng": torch.get_rng_state(),
            }
            torch.save(state, tmp / "training_state.pt")
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for old in sorted(self.checkpoint_dir.glob("step_*"))[: -self.config.keep_checkpoints]:
            shutil.rmtree(old)
        return final

    def load_checkpoint(self, path: Path) -> None:
        import safetensors.torch

        safetensors.torch.load_model(self.policy, path / "model.safetensors", strict=True)
        state = torch.load(path / "training_state.pt", weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        self.step = state["step"]
        self.elapsed_s = state["elapsed_s"]

    # ---- loop ----------------------------------------------------------------------------
    def train_step(self, batch: dict) -> dict[str, float]:
        loss, metrics = self.policy(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.policy.after_optimizer_step()
        return {**metrics, "grad_norm": grad_norm.item(), "lr": self.scheduler.get_last_lr()[0]}

    def run(self, resume: bool = False) -> Policy:
        c = self.config
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.dir / "train_config.json", json.dumps(asdict(c), indent=2) + "\n")
        latest = self.latest_checkpoint()
        if resume and latest is not None:
            self.load_checkpoint(latest)
        elif latest is not None:
            raise FileExistsError(
                f"{self.checkpoint_dir} already holds checkpoints: pass resume to continue "
                "that run, or choose a new run folder"
            )
        else:
            torch.manual_seed(c.seed)
        writer = _tensorboard(self.dir)
        log = open(self.dir / "metrics.jsonl", "a")  # noqa: SIM115 - open for the whole loop
        self.policy.train()
        start, before = time.perf_counter(), self.elapsed_s
        with log, tqdm(total=c.steps, initial=self.step, desc=self.dir.name, unit="step") as bar:
            while self.step < c.steps:
                index = batch_indices(len(self.dataset), c.batch_size, c.seed, self.step)
                metrics = self.train_step(self.dataset.batch(index))
                self.step += 1
                self.elapsed_s = before + time.perf_counter() - start
                bar.update(1)
                if self.step % c.log_every == 0 or self.step == c.steps:
                    row = {"step": self.step, "time_s": round(self.elapsed_s, 2)}
                    row.update({k: round(v, 6) for k, v in metrics.items()})
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                    if writer is not None:
                        for k, v in metrics.items():
                            writer.add_scalar(k, v, self.step)
                if self.step % c.checkpoint_every == 0 or self.step == c.steps:
                    self.save_checkpoint()
        if writer is not None:
            writer.close()
        return self.policy


def _tensorboard(directory: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(directory / "tensorboard"))
