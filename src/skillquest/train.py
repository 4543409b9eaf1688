"""One trainer for every policy and stage: AdamW, warmup + cosine schedule, gradient
clipping, seeds, a progress bar, metrics to JSONL (and TensorBoard when installed), atomic
checkpoints every N steps and at the end, and exact resume.

A stage's folder:

    <stage_dir>/train_config.json
    <stage_dir>/metrics.jsonl
    <stage_dir>/checkpoints/step_000500/{config.json, model.safetensors, training_state.pt}

Batches are a function of (seed, step) and the torch RNG state is checkpointed, so a run
killed and resumed ends with the same weights as one that never stopped.

Data-parallel training runs on Hugging Face Accelerate: launched with `accelerate launch` (or
torchrun), every process takes its share of each step's batch (`batch_size` is the global
batch), gradients are averaged by DDP, and only the main process logs and writes
checkpoints. `mixed_precision` (bf16, or fp16 with loss scaling) is torch.autocast;
gradient accumulation splits each process's share into micro-batches.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import shutil
import sys
import tempfile
import time
from contextlib import nullcontext
from dataclasses import asdict, replace
from pathlib import Path

import torch
from accelerate import Accelerator, PartialState
from accelerate.utils import gather_object, send_to_device
from tqdm import tqdm

from skillquest.configs import TrainConfig
from skillquest.data.augmentation import ImageAugmentation, camera_keys
from skillquest.data.dataset import DemoDataset
from skillquest.policies.base import Policy, select_rows
from skillquest.serialization import atomic_write_text, load_weights
from skillquest.tracking import Tracker


def _cpu_only() -> bool:
    """Machines without an accelerator train on the CPU, over gloo when distributed."""
    return not torch.accelerator.is_available()


class NonFiniteError(ArithmeticError):
    """Training produced a NaN or infinite loss or gradient."""


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AMX or AVX-512 bf16)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:  # not Linux: no way to tell, stay exact
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(setting: str, device: str) -> str:
    """`auto` → bf16 where the device computes in bf16 fast, else no (fp32)."""
    if setting not in ("auto", "no", "bf16", "fp16"):
        raise ValueError(f"mixed_precision must be auto, no, bf16 or fp16, got {setting!r}")
    if setting != "auto":
        return setting
    if device == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "no"
    if device == "cpu":
        return "bf16" if cpu_has_fast_bf16() else "no"
    return "no"


def process_state() -> PartialState:
    """This process's place in a launch by `accelerate launch` or torchrun (one process when
    started plainly)."""
    return PartialState(cpu=_cpu_only())


def batch_indices(num_samples: int, batch_size: int, seed: int, step: int) -> torch.Tensor:
    """Samples of one step: epoch-wise random permutations, a pure function of the step."""
    per_epoch = max(num_samples // batch_size, 1)
    epoch, position = divmod(step, per_epoch)
    perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed + 7919 * epoch))
    chosen = perm[position * batch_size : (position + 1) * batch_size]
    if len(chosen) < batch_size:  # fewer samples than a batch: draw with repetition
        chosen = perm[torch.arange(batch_size) % num_samples]
    return chosen


CHECKPOINT_FILES = ("config.json", "model.safetensors", "training_state.pt")


def complete_checkpoints(directory: Path) -> list[Path]:
    """The step_* folders of `directory` that hold every checkpoint file, oldest first."""
    if not directory.exists():
        return []
    found = sorted(directory.glob("step_*"))
    return [p for p in found if all((p / name).is_file() for name in CHECKPOINT_FILES)]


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
        self,
        policy: Policy,
        dataset: DemoDataset,
        config: TrainConfig,
        stage_dir: str | Path,
        accelerator: Accelerator | None = None,
        tracker: Tracker | None = None,
    ) -> None:
        """`tracker`: where the logged rows also go (TensorBoard, W&B; skillquest.tracking)."""
        self.accelerator = accelerator or Accelerator(cpu=_cpu_only())
        self.tracker = tracker or Tracker(stage_dir)
        device = self.accelerator.device.type
        config = replace(config, mixed_precision=resolve_precision(config.mixed_precision, device))
        shares = self.accelerator.num_processes * config.gradient_accumulation
        if config.batch_size % shares:
            raise ValueError(
                f"batch_size {config.batch_size} must split evenly into {shares} micro-batches "
                f"({self.accelerator.num_processes} processes x gradient_accumulation "
                f"{config.gradient_accumulation})"
            )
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
        optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
        # The schedule is over optimizer steps of the global batch: not handed to Accelerate,
        # which would step it once per process.
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, config)
        )
        self.optimizer = optimizer
        # Accelerate places the model and wraps it in DDP; mixed precision is autocast here
        # (Accelerate's setting is process-global, and stages may differ).
        self.model = self.accelerator.prepare_model(policy)
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(config.mixed_precision)
        self.autocast = (lambda: torch.autocast(device, dtype=dtype)) if dtype else nullcontext
        self.scaler = torch.amp.GradScaler(device) if config.mixed_precision == "fp16" else None
        self.targets: dict[str, torch.Tensor] = {}  # per window, from frozen weights
        cameras = camera_keys(policy.config.obs_shapes)
        augment = cameras and config.augmentation and policy.observes
        self.augmentation = ImageAugmentation(cameras) if augment else None
        self.step = 0
        self.elapsed_s = 0.0  # training time over all sessions of this run, resumes included

    # ---- checkpoints ---------------------------------------------------------------------
    @property
    def checkpoint_dir(self) -> Path:
        return self.dir / "checkpoints"

    def latest_checkpoint(self) -> Path | None:
        found = complete_checkpoints(self.checkpoint_dir)
        return found[-1] if found else None

    def save_checkpoint(self) -> Path:
        """Write into a temporary folder, then rename: a crash never leaves half a checkpoint.
        The main process writes; every process's RNG state goes in."""
        rng_states = gather_object([torch.get_rng_state()])
        final = self.checkpoint_dir / f"step_{self.step:07d}"
        if self.accelerator.is_main_process:
            self._write_checkpoint(final, rng_states)
        self.accelerator.wait_for_everyone()
        return final

    def _write_checkpoint(self, final: Path, rng_states: list[torch.Tensor]) -> None:
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=self.checkpoint_dir, prefix=".tmp_"))
        try:
            self.policy.save_pretrained(tmp)
            state = {
                "step": self.step,
                "elapsed_s": self.elapsed_s,
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "torch_rng": rng_states,
            }
            torch.save(state, tmp / "training_state.pt")
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for old in sorted(self.checkpoint_dir.glob("step_*"))[: -self.config.keep_checkpoints]:
            # Renamed first: a kill while deleting leaves a .tmp_ folder, not half a step_.
            doomed = self.checkpoint_dir / f".tmp_pruned_{old.name}"
            os.replace(old, doomed)
            shutil.rmtree(doomed)

    def load_checkpoint(self, path: Path) -> None:
        load_weights(self.policy, path / "model.safetensors")
        try:
            state = torch.load(path / "training_state.pt", weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
            raise ValueError(f"{path / 'training_state.pt'} cannot be loaded: {e}") from e
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        rng = state["torch_rng"]
        if len(rng) == self.accelerator.num_processes:
            torch.set_rng_state(rng[self.accelerator.process_index])
        else:  # resumed on another number of processes: new random streams
            torch.manual_seed(
                self.config.seed + 1_000_003 * self.step + self.accelerator.process_index
            )
        self.step = state["step"]
        self.elapsed_s = state["elapsed_s"]

    def _resume_from_newest_intact(self) -> None:
        """Load the newest checkpoint that loads; a corrupt one is said and skipped."""
        for path in reversed(complete_checkpoints(self.checkpoint_dir)):
            try:
                self.load_checkpoint(path)
                return
            except ValueError as e:
                if self.accelerator.is_main_process:
                    print(f"{self.dir.name}: skipping a corrupt checkpoint: {e}", file=sys.stderr)
        raise ValueError(f"no intact checkpoint in {self.checkpoint_dir} to resume from")

    def _truncate_metrics(self, step: int) -> None:
        """Drop the logged rows past `step`: a resumed run logs them again."""
        path = self.dir / "metrics.jsonl"
        if path.exists():
            rows = path.read_text().splitlines()
            kept = [r for r in rows if r.strip() and json.loads(r)["step"] <= step]
            if len(kept) < len(rows):
                atomic_write_text(path, "".join(r + "\n" for r in kept))

    # ---- targets of frozen weights -------------------------------------------------------
    def frozen_targets(self, chunk: int = 1024) -> dict[str, torch.Tensor]:
        """The policy's `frozen_targets` for every window of the dataset, computed once and
        cached in the stage folder (targets.safetensors), recomputed when the frozen weights
        or the data differ from those they were computed with."""
        import safetensors.torch

        weights = self.policy.frozen_targets_fingerprint()
        if weights is None:
            return {}
        key = hashlib.sha256(f"{weights}:{self.dataset.fingerprint()}".encode()).hexdigest()
        path = self.dir / "targets.safetensors"
        acc = self.accelerator
        with acc.main_process_first():  # the main process computes, the others read
            if path.exists():
                with safetensors.safe_open(str(path), "pt") as f:
                    if (f.metadata() or {}).get("key") == key:
                        return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
            parts: dict[str, list[torch.Tensor]] = {}
            rows = torch.arange(len(self.dataset))
            bar = tqdm(rows.split(chunk), desc="prior targets", disable=not acc.is_main_process)
            with torch.no_grad():
                for index in bar:
                    batch = send_to_device(self.dataset.batch(index), acc.device)
                    for k, v in self.policy.frozen_targets(batch).items():
                        parts.setdefault(k, []).append(v.cpu())
            targets = {k: torch.cat(v) for k, v in parts.items()}
            if acc.is_main_process:
                self.dir.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + ".tmp")
                safetensors.torch.save_file(targets, str(tmp), metadata={"key": key})
                os.replace(tmp, path)
        return targets

    # ---- loop ----------------------------------------------------------------------------
    def train_step(self, batch: dict) -> dict[str, float]:
        """One optimizer step on this process's share of the global batch, in micro-batches."""
        acc = self.accelerator
        micro = self.config.gradient_accumulation
        size = len(batch["actions"]) // micro
        totals: dict[str, float] = {}
        self.optimizer.zero_grad(set_to_none=True)
        for k in range(micro):
            part = select_rows(batch, slice(k * size, (k + 1) * size))
            # Gradients are averaged across processes only after the last micro-batch.
            with acc.no_sync(self.model) if k < micro - 1 else nullcontext():
                with self.autocast():
                    loss, metrics = self.model(send_to_device(part, acc.device))
                loss = loss / micro
                (self.scaler.scale(loss) if self.scaler else loss).backward()
            for key, value in metrics.items():
                totals[key] = totals.get(key, 0.0) + value / micro
        if self.scaler:
            self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.config.grad_clip)
        # fp16's scaler skips overflowing steps itself; anywhere else a non-finite loss (hence
        # gradient) would turn the weights into NaN: stop before the optimizer step. The norm
        # is of the averaged gradients, so every process of a launch stops together.
        if self.scaler is None and not grad_norm.isfinite():
            raise NonFiniteError(
                f"{self.dir}: non-finite loss ({totals['loss']}) or gradient norm "
                f"({float(grad_norm)}) at step {self.step + 1}; the weights were not updated "
                f"and the last checkpoint ({self.latest_checkpoint() or 'none yet'}) is intact"
            )
        if self.scaler:
            self.scaler.step(self.optimizer)  # skipped when the scaled gradients overflowed
            self.scaler.update()
        else:
            self.optimizer.step()
        self.scheduler.step()
        self.policy.after_optimizer_step()
        return {**totals, "grad_norm": float(grad_norm), "lr": self.scheduler.get_last_lr()[0]}

    def mean_over_processes(self, metrics: dict[str, float]) -> dict[str, float]:
        if self.accelerator.num_processes == 1:
            return metrics
        values = torch.tensor(list(metrics.values()), device=self.accelerator.device)
        values = self.accelerator.reduce(values, reduction="mean")
        return dict(zip(metrics, values.tolist(), strict=True))

    def run(self, resume: bool = False) -> Policy:
        c, acc = self.config, self.accelerator
        main = acc.is_main_process
        latest = self.latest_checkpoint()
        if latest is not None and not resume:
            raise FileExistsError(
                f"{self.checkpoint_dir} already holds checkpoints: pass resume to continue "
                "that run, or choose a new run folder"
            )
        acc.wait_for_everyone()  # every process has looked before the main one writes
        if main:
            self.dir.mkdir(parents=True, exist_ok=True)
            text = json.dumps(asdict(c), indent=2) + "\n"
            atomic_write_text(self.dir / "train_config.json", text)
            # What a killed earlier session left: temporary and incomplete folders.
            complete = set(complete_checkpoints(self.checkpoint_dir))
            for leftover in [
                *self.checkpoint_dir.glob(".tmp_*"),
                *self.checkpoint_dir.glob("step_*"),
            ]:
                if leftover not in complete:
                    shutil.rmtree(leftover, ignore_errors=True)
        if latest is not None:
            self._resume_from_newest_intact()
            if main:
                self._truncate_metrics(self.step)
        else:
            torch.manual_seed(c.seed + acc.process_index)
        if main:
            print(f"{self.dir.name}: mixed precision {c.mixed_precision} on {acc.device.type}")
        # A stage already at its end (a resumed, finished run) needs no targets.
        self.targets = self.frozen_targets() if self.step < c.steps else {}
        if main:
            self.tracker.start_stage(self.dir.name, self.step)
        log = open(self.dir / "metrics.jsonl", "a") if main else nullcontext()  # noqa: SIM115
        self.model.train()
        start, before = time.perf_counter(), self.elapsed_s
        last_log = (self.step, before)  # for the throughput of each logged interval
        bar = tqdm(
            total=c.steps, initial=self.step, desc=self.dir.name, unit="step", disable=not main
        )
        with log, bar:
            while self.step < c.steps:
                index = batch_indices(len(self.dataset), c.batch_size, c.seed, self.step)
                mine = index[acc.process_index :: acc.num_processes]  # this process's share
                batch = self.dataset.batch(mine)
                batch.update({k: v[mine] for k, v in self.targets.items()})
                if self.augmentation is not None:  # training batches only, never evaluation
                    batch = self.augmentation(send_to_device(batch, acc.device))
                metrics = self.train_step(batch)
                self.step += 1
                self.elapsed_s = before + time.perf_counter() - start
                bar.update(1)
                if self.step % c.log_every == 0 or self.step == c.steps:
                    metrics = self.mean_over_processes(metrics)
                    steps, seconds = self.step - last_log[0], self.elapsed_s - last_log[1]
                    metrics["samples_per_s"] = steps * c.batch_size / max(seconds, 1e-9)
                    last_log = (self.step, self.elapsed_s)
                    if main:
                        row = {"step": self.step, "time_s": round(self.elapsed_s, 2)}
                        row.update({k: round(v, 6) for k, v in metrics.items()})
                        log.write(json.dumps(row) + "\n")
                        log.flush()
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                        self.tracker.log_metrics(self.dir.name, self.step, metrics)
                if self.step % c.checkpoint_every == 0 or self.step == c.steps:
                    self.save_checkpoint()
        return self.policy
