"""`skillquest demo`: collect → train → evaluate on five easy MetaWorld tasks, on 2 CPU cores."""

from __future__ import annotations

from pathlib import Path

from skillquest.data.collect import CollectConfig, collect
from skillquest.evaluate import EvalConfig
from skillquest.pipeline import RunConfig, evaluate_run, train
from skillquest.train import TrainConfig

TASKS = ("button-press-topdown", "door-open", "drawer-close", "reach", "window-open")
DEMOS = 50
# A higher learning rate than the paper's 1e-4, with warmup and tighter clipping, so that a
# small model trains in minutes.
TRAINING = {
    "batch_size": 128,
    "lr": 1e-3,
    "warmup_steps": 100,
    "grad_clip": 1.0,
    "checkpoint_every": 500,
}


def demo(
    out: str | Path = "runs/demo",
    data_dir: str | Path = "data/metaworld-demo",
    tasks: tuple[str, ...] = TASKS,
    num_demos: int = DEMOS,
    tokenizer_steps: int = 1000,
    prior_steps: int = 2000,
    episodes: int = 50,
    workers: int = 2,
    seed: int = 0,
    eval_seed: int = 1,
) -> dict:
    collect(
        CollectConfig(
            tasks=tasks,
            out_dir=str(data_dir),
            num_demos=num_demos,
            obs_keys=("obs_gt",),
            workers=workers,
        )
    )
    run = RunConfig(
        data_dir=str(data_dir),
        tasks=tasks,
        preset="small",
        stages={
            "tokenizer": TrainConfig(steps=tokenizer_steps, seed=seed, **TRAINING),
            # fp32: the small prior trains faster without bf16 autocast on this kind of CPU
            # (1213 against 965 samples/s, benchmarks/core_speed.py --preset small).
            "prior": TrainConfig(steps=prior_steps, mixed_precision="no", seed=seed, **TRAINING),
        },
    )
    train(run, out, resume=True)
    return evaluate_run(out, EvalConfig(episodes=episodes, seed=eval_seed))
