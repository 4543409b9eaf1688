"""The recipes behind the CLI: train a policy (every training stage in order), fine-tune it
few-shot, evaluate a run, and the demo that chains collect → train → eval.

A run folder:

    runs/<name>/config.json              RunConfig: policy, data, tasks, preset, stages
    runs/<name>/<stage>/                 each stage's checkpoints and metrics.jsonl
    runs/<name>/policy/                  the trained policy (config.json + model.safetensors)
    runs/<name>/eval/                    eval_info.json, results.md
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from skillquest.data.collect import CollectConfig, collect
from skillquest.data.dataset import DemoDataset
from skillquest.envs import metaworld as mw
from skillquest.evaluate import EvalConfig, evaluate_metaworld, write_report
from skillquest.policies import Policy, load_policy, make_policy
from skillquest.serialization import atomic_write_text, config_from_dict
from skillquest.train import TrainConfig, Trainer


@dataclass
class RunConfig:
    data_dir: str
    tasks: tuple[str, ...]
    policy: str = "quest"
    obs_keys: tuple[str, ...] = ("obs_gt",)
    preset: str = "small"
    image_size: int = 128  # of <camera>_rgb observations
    num_demos: int | None = None  # per task; None: all
    stages: dict[str, TrainConfig] = field(default_factory=dict)  # per training stage
    finetune_from: str | None = None  # a run whose policy this one fine-tunes


def task_ids() -> dict[str, int]:
    """One id per MetaWorld task (all 50), so pretraining and fine-tuning share them."""
    return {t: i for i, t in enumerate(mw.all_tasks())}


def load_dataset(run: RunConfig, policy: Policy) -> DemoDataset:
    files = [Path(run.data_dir) / f"{t}.hdf5" for t in run.tasks]
    return DemoDataset(
        files,
        run.obs_keys,
        task_ids(),
        policy.sequence_length,
        policy.config.obs_history,
        run.num_demos,
    )


def save_run_config(run: RunConfig, run_dir: Path) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.json", json.dumps(asdict(run), indent=2) + "\n")


def load_run_config(run_dir: str | Path) -> RunConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a skillquest run folder")
    return config_from_dict(RunConfig, json.loads(path.read_text()))


def _run_stage(
    policy: Policy, stage: str, run: RunConfig, dataset: DemoDataset, run_dir: Path, resume: bool
) -> None:
    if stage not in run.stages:
        raise ValueError(
            f"no training settings for stage {stage!r} of {run.policy} "
            f"(given: {sorted(run.stages)})"
        )
    policy.set_stage(stage)
    Trainer(policy, dataset, run.stages[stage], run_dir / stage).run(resume=resume)


def train(run: RunConfig, run_dir: str | Path, resume: bool = False) -> Policy:
    """Every training stage of the policy in order (QueST: tokenizer, then prior with the
    tokenizer frozen); saves runs/<name>/policy."""
    run_dir = Path(run_dir)
    shapes = {k: mw.obs_shape(k, run.image_size) for k in run.obs_keys}
    policy = make_policy(run.policy, run.preset, mw.ACTION_DIM, shapes, num_tasks=len(task_ids()))
    save_run_config(run, run_dir)
    dataset = load_dataset(run, policy)
    policy.set_obs_stats(dataset.obs_stats())
    for stage in policy.training_stages:
        _run_stage(policy, stage, run, dataset, run_dir, resume)
    policy.save_pretrained(run_dir / "policy")
    return policy


def finetune(run: RunConfig, run_dir: str | Path, resume: bool = False) -> Policy:
    """Few-shot: the policy of a pretrained run on a few demos of new tasks (QueST: the prior
    and the decoder). Observation keys and statistics stay those of the pretrained policy."""
    if run.finetune_from is None:
        raise ValueError("finetune needs the pretrained run (finetune_from)")
    run_dir = Path(run_dir)
    policy = load_policy(Path(run.finetune_from) / "policy")
    pretrained = load_run_config(run.finetune_from)
    if len(run.stages) != 1:
        raise ValueError(f"finetune takes one stage's training settings, got {sorted(run.stages)}")
    run = replace(
        run,
        policy=pretrained.policy,
        preset=pretrained.preset,
        obs_keys=tuple(policy.config.obs_shapes),
        stages={policy.finetune_stage: next(iter(run.stages.values()))},
    )
    save_run_config(run, run_dir)
    dataset = load_dataset(run, policy)
    _run_stage(policy, policy.finetune_stage, run, dataset, run_dir, resume)
    policy.save_pretrained(run_dir / "policy")
    return policy


def evaluate_run(
    run_dir: str | Path, config: EvalConfig, tasks: tuple[str, ...] | None = None
) -> dict:
    run = load_run_config(run_dir)
    policy = load_policy(Path(run_dir) / "policy")
    return evaluate_metaworld(
        policy, tasks or run.tasks, task_ids(), config, Path(run_dir) / "eval"
    )


def evaluate_checkpoints(
    run_dir: str | Path, config: EvalConfig, tasks: tuple[str, ...] | None = None
) -> dict:
    """Evaluate every checkpoint of a run's last stage; eval_info of the best one, with
    each checkpoint's mean success under `checkpoints` (the paper's few-shot reporting:
    the best of 10 evenly spaced checkpoints)."""
    run_dir = Path(run_dir)
    run = load_run_config(run_dir)
    stage = list(run.stages)[-1]
    found = sorted((run_dir / stage / "checkpoints").glob("step_*"))
    if not found:
        raise FileNotFoundError(f"no checkpoints in {run_dir / stage / 'checkpoints'}")
    infos = {}
    for checkpoint in found:
        out = run_dir / "eval" / "checkpoints" / checkpoint.name
        infos[checkpoint.name] = evaluate_metaworld(
            load_policy(checkpoint), tasks or run.tasks, task_ids(), config, out
        )
    best = max(infos, key=lambda k: infos[k]["overall"]["mean_task_pc_success"])
    info = {
        **infos[best],
        "best_checkpoint": best,
        "checkpoints": {k: v["overall"]["mean_task_pc_success"] for k, v in infos.items()},
    }
    write_report(info, run_dir / "eval")
    return info


# The demo: easy-to-learn tasks, state observations, the small preset, 2 CPU cores.
DEMO_TASKS = ("button-press-topdown", "door-open", "drawer-close", "reach", "window-open")
# A higher learning rate than the paper's 1e-4, with warmup and tighter clipping, so that a
# small model trains in minutes.
DEMO_TRAINING = {
    "batch_size": 128,
    "lr": 1e-3,
    "warmup_steps": 100,
    "grad_clip": 1.0,
    "checkpoint_every": 500,
}


def demo(
    out: str | Path = "runs/demo",
    data_dir: str | Path = "data/metaworld-demo",
    tasks: tuple[str, ...] = DEMO_TASKS,
    num_demos: int = 50,
    tokenizer_steps: int = 1000,
    prior_steps: int = 2000,
    episodes: int = 20,
    workers: int = 2,
) -> dict:
    torch.set_num_threads(2)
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
            "tokenizer": TrainConfig(steps=tokenizer_steps, **DEMO_TRAINING),
            "prior": TrainConfig(steps=prior_steps, **DEMO_TRAINING),
        },
    )
    train(run, out, resume=True)
    return evaluate_run(out, EvalConfig(episodes=episodes))
