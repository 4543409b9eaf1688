"""The recipes behind the CLI: train a policy (every training stage in order), fine-tune it
few-shot, evaluate a run (multi-run recipes are in `experiments/`).

A run folder:

    runs/<name>/config.json              RunConfig: policy, data, tasks, preset, stages
    runs/<name>/<stage>/                 each stage's checkpoints and metrics.jsonl
    runs/<name>/policy/                  the trained policy (config.json + model.safetensors)
    runs/<name>/eval/<settings>/         eval_info.json, results.md (one per setting)
    runs/<name>/eval/latest.json         the folder of the newest evaluation
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

from skillquest.data.dataset import DemoDataset, check_files
from skillquest.data.language import CLIP_MODEL, embed_instructions
from skillquest.data.lerobot import LeRobotData, obs_key, read_lerobot
from skillquest.envs import libero as lb
from skillquest.envs import metaworld as mw
from skillquest.evaluate import (
    Envs,
    EvalConfig,
    LiberoEnvs,
    MetaWorldEnvs,
    action_errors,
    rollout,
    write_report,
)
from skillquest.policies import load_policy, make_policy, policy_config
from skillquest.policies.base import Policy
from skillquest.serialization import atomic_write_text, config_from_dict, read_json
from skillquest.tracking import Tracker
from skillquest.train import TrainConfig, Trainer, complete_checkpoints, process_state


@dataclass
class RunConfig:
    data_dir: str
    tasks: tuple[str, ...]
    policy: str = "quest"
    suite: str = "metaworld"  # or a LIBERO suite: libero_90, libero_10, ...
    obs_keys: tuple[str, ...] = ("obs_gt",)  # LeRobot data: feature names (observation.state)
    # hdf5: the suite's demonstration files; lerobot: a LeRobot dataset (folder or Hub id)
    # in data_dir, its task strings as instructions (skillquest.data.lerobot).
    data_format: str = "hdf5"
    # Learn actions scaled to [-1, 1] from the data's range (Policy.set_action_range);
    # None: for LeRobot data (any units), not for MetaWorld / LIBERO (already in [-1, 1]).
    normalize_actions: bool | None = None
    preset: str = "small"
    image_size: int = 128  # of camera observations
    num_demos: int | None = None  # per task; None: all
    demo_indices: tuple[int, ...] | None = None  # or exactly these demos (demo_<i>)
    stages: dict[str, TrainConfig] = field(default_factory=dict)  # per training stage
    finetune_from: str | None = None  # a run whose policy this one fine-tunes
    # LIBERO: the task is given by its instruction, embedded by a frozen text encoder.
    text_encoder: str = "clip"  # clip | hash (skillquest.data.language)
    text_model: str = CLIP_MODEL  # for clip: a hub id or a local folder
    # Few-shot (QueST): the decoder-loss weight and whether the decoder is fine-tuned at all;
    # None keeps the pretrained policy's values.
    decoder_loss_weight: float | None = None
    finetune_decoder: bool | None = None
    # Fields of the policy's config over its preset (QueST's tokenizer fields under
    # "tokenizer"), e.g. {"execution_horizon": 2, "tokenizer": {"codebook_size": 256}}.
    policy_config: dict[str, Any] = field(default_factory=dict)
    # The named protocol (skillquest.protocols) the run started from, and the options given
    # explicitly that differ from it.
    protocol: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.data_format not in ("hdf5", "lerobot"):
            raise ValueError(f"data_format must be hdf5 or lerobot, got {self.data_format!r}")
        if self.suite != "metaworld" and self.suite not in lb.SUITES:
            raise ValueError(
                f"unknown suite {self.suite!r}; choose metaworld or one of {lb.SUITES}"
            )

    @property
    def is_libero(self) -> bool:
        return self.suite != "metaworld" and not self.is_lerobot

    @property
    def is_lerobot(self) -> bool:
        return self.data_format == "lerobot"


def task_ids(suite: str = "metaworld") -> dict[str, int]:
    """One id per task of the benchmark (MetaWorld: all 50; LIBERO: every suite's tasks),
    so pretraining and fine-tuning share them."""
    if suite == "metaworld":
        return {t: i for i, t in enumerate(mw.all_tasks())}
    names = dict.fromkeys(t for s in lb.SUITES for t in lb.task_names(s))
    return {t: i for i, t in enumerate(names)}


def resolve_tasks(suite: str, spec: str) -> tuple[str, ...]:
    """Task names from the command line: MetaWorld's sets (ml45, mt50, …), LIBERO's `all`
    (the suite's tasks), or a comma-separated list."""
    if suite == "metaworld":
        return tuple(mw.task_set(spec))
    if spec == "all":
        return tuple(lb.task_names(suite))
    tasks = tuple(spec.split(","))
    for t in tasks:
        lb.task_index(suite, t)  # a clear error for a task of another suite
    return tasks


def task_embeddings(run: RunConfig, tasks: tuple[str, ...], run_dir: Path) -> dict | None:
    """LIBERO: each task's instruction embedding (cached in the run folder); LeRobot data:
    of each task string; else None."""
    if run.is_lerobot:
        instructions = {t: t for t in tasks}
    elif run.is_libero:
        instructions = {t: lb.instruction(run.suite, t) for t in tasks}
    else:
        return None
    with process_state().main_process_first():  # one process runs the encoder, the rest read
        embs = embed_instructions(
            list(instructions.values()), run.text_encoder, run.text_model, cache_dir=run_dir
        )
    return {t: embs[i] for t, i in instructions.items()}


def demo_files(run: RunConfig) -> list[Path]:
    if run.is_libero:
        return [Path(run.data_dir) / lb.demo_file(run.suite, t) for t in run.tasks]
    return [Path(run.data_dir) / f"{t}.hdf5" for t in run.tasks]


@dataclass
class Demos:
    """A run's demonstrations as far as building a policy needs them (files checked);
    LeRobot data is read here once, and kept for `load_dataset`."""

    action_dim: int
    obs_shapes: dict[str, tuple[int, ...]]
    task_ids: dict[str, int]
    lerobot: LeRobotData | None = None


def read_demos(run: RunConfig) -> Demos:
    if run.is_lerobot:
        data = read_lerobot(run.data_dir, run.obs_keys or None, run.image_size)
        unknown = sorted(set(run.tasks) - set(data.tasks))
        if unknown:
            raise ValueError(f"{data.root}: no episodes of task(s) {unknown} ({data.tasks})")
        data.episodes, data.episode_index = _chosen(run, data)
        ids = {t: i for i, t in enumerate(sorted(data.tasks))}
        return Demos(data.episodes[0][1].shape[1], data.obs_shapes(), ids, data)
    bench = lb if run.is_libero else mw
    check_files(demo_files(run), run.obs_keys)
    shapes = {k: bench.obs_shape(k, run.image_size) for k in run.obs_keys}
    return Demos(bench.ACTION_DIM, shapes, task_ids(run.suite))


def _obs_stats(dataset: DemoDataset, demos: Demos) -> dict:
    """Observation statistics: the data's; a LeRobot dataset's own (meta/stats.json, over
    all its episodes, as LeRobot normalizes) where it has them."""
    stats = dataset.obs_stats()
    for feature, values in demos.lerobot.stats.items() if demos.lerobot else ():
        key = obs_key(feature)
        if key in stats and {"mean", "std"} <= set(values):
            stats[key] = {k: torch.tensor(values[k]).float() for k in ("mean", "std")}
    return stats


def _chosen(run: RunConfig, data: LeRobotData) -> tuple[list, list[int]]:
    """The LeRobot episodes of the run's tasks, its demo_indices or first num_demos each."""
    kept, index, per_task = [], [], dict.fromkeys(run.tasks, 0)
    for e, episode in zip(data.episode_index, data.episodes, strict=True):
        task = episode[0]
        if task not in per_task or (run.demo_indices and e not in run.demo_indices):
            continue
        if run.num_demos is not None and per_task[task] >= run.num_demos:
            continue
        per_task[task] += 1
        kept.append(episode)
        index.append(e)
    if run.num_demos is not None and min(per_task.values()) < run.num_demos:
        raise ValueError(
            f"{data.root}: fewer than {run.num_demos} episodes of some task: {per_task}"
        )
    return kept, index


def load_dataset(
    run: RunConfig, policy: Policy, task_embs: dict | None, demos: Demos | None = None
) -> DemoDataset:
    """The run's demos in the policy's windows, actions in the policy's units; `task_embs`
    from `task_embeddings`, `demos` from `read_demos` (read again when not given)."""
    demos = demos or read_demos(run)
    if demos.lerobot is not None:
        dataset = DemoDataset.from_episodes(
            demos.lerobot.episodes,
            tuple(demos.obs_shapes),
            demos.task_ids,
            policy.sequence_length,
            policy.config.obs_history,
            task_embs,
            source=str(demos.lerobot.root),
        )
    else:
        dataset = _hdf5_dataset(run, policy, task_embs)
    dataset.normalize_actions(policy.normalize_actions)
    return dataset


def _hdf5_dataset(run: RunConfig, policy: Policy, task_embs: dict | None) -> DemoDataset:
    return DemoDataset(
        demo_files(run),
        run.obs_keys,
        task_ids(run.suite),
        policy.sequence_length,
        policy.config.obs_history,
        run.num_demos,
        run.demo_indices,
        task_embs,
    )


_LOCKS: dict[Path, Any] = {}  # run folder -> its open lock file, held until the process ends


def lock_run(run_dir: Path) -> None:
    """Hold `run_dir/.lock` for the life of this process, or refuse with the holder's PID.
    The OS drops the lock of a process that dies, so a stale lock is simply taken over."""
    key = run_dir.resolve()
    if key in _LOCKS:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    handle = open(run_dir / ".lock", "a+")  # noqa: SIM115 - kept open to hold the lock
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "unknown"
        handle.close()
        raise FileExistsError(
            f"{run_dir} is in use by process {holder} (a train or finetune running there); "
            "wait for it to end or choose another run folder"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    _LOCKS[key] = handle


def start_run(run: RunConfig, run_dir: Path, resume: bool) -> None:
    """Lock the run folder and write the run's config.json; an existing run is only
    continued (`resume`), and only with the settings it was started with."""
    state = process_state()
    if state.is_main_process:
        lock_run(run_dir)
    path = run_dir / "config.json"
    if path.exists():
        if not resume:
            raise FileExistsError(
                f"{run_dir} already holds a run: pass resume to continue it, or choose a new "
                "run folder"
            )
        saved = load_run_config(run_dir)
        changed = [f.name for f in fields(RunConfig) if not _same(saved, run, f.name)]
        if changed:
            diff = "; ".join(
                f"{name}: {getattr(saved, name)!r} -> {getattr(run, name)!r}" for name in changed
            )
            raise ValueError(
                f"{path} was started with other settings ({', '.join(changed)}): resume it "
                f"with those, or choose a new run folder. Saved -> given: {diff}"
            )
    state.wait_for_everyone()  # every process has looked before the main one writes
    if state.is_main_process:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(asdict(run), indent=2) + "\n")
    state.wait_for_everyone()


@contextmanager
def started(run: RunConfig, run_dir: Path, resume: bool) -> Iterator[None]:
    """`start_run`, undone when the setup inside fails (data that does not load, say): a
    failed start leaves nothing that blocks the corrected command."""
    new = not (run_dir / "config.json").exists()
    start_run(run, run_dir, resume)
    try:
        yield
    except BaseException:
        if new and process_state().is_main_process:
            (run_dir / "config.json").unlink(missing_ok=True)
        raise


def _same(a: RunConfig, b: RunConfig, name: str) -> bool:
    """Paths compare as the folders they name (./data/ is data)."""
    x, y = getattr(a, name), getattr(b, name)
    if name in ("data_dir", "finetune_from") and x is not None and y is not None:
        return Path(x).resolve() == Path(y).resolve()
    return x == y


def load_run_config(run_dir: str | Path) -> RunConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a skillquest run folder")
    data = read_json(path)
    try:
        return config_from_dict(RunConfig, data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from e


def run_tracker(run_dir: Path, run: RunConfig, log_to: Sequence[str]) -> Tracker:
    """The run's TensorBoard / W&B logging (skillquest.tracking) on the main process of a
    launch; a tracker that does nothing elsewhere and when `log_to` names no backend."""
    backends = log_to if process_state().is_main_process else ()
    return Tracker(run_dir, backends, {"run": asdict(run)})


def _run_stage(
    policy: Policy,
    stage: str,
    run: RunConfig,
    dataset: DemoDataset,
    run_dir: Path,
    resume: bool,
    tracker: Tracker,
) -> None:
    if stage not in run.stages:
        raise ValueError(
            f"no training settings for stage {stage!r} of {run.policy} "
            f"(given: {sorted(run.stages)})"
        )
    policy.set_stage(stage)
    Trainer(policy, dataset, run.stages[stage], run_dir / stage, tracker=tracker).run(resume)


def save_policy(policy: Policy, run_dir: Path) -> None:
    state = process_state()
    if state.is_main_process:
        policy.save_pretrained(run_dir / "policy")
    state.wait_for_everyone()


def train(
    run: RunConfig, run_dir: str | Path, resume: bool = False, log_to: Sequence[str] = ()
) -> Policy:
    """Every training stage of the policy in order (QueST: tokenizer, then prior with the
    tokenizer frozen); saves runs/<name>/policy. `log_to`: tensorboard and/or wandb."""
    return train_with_data(run, Path(run_dir), resume, log_to)[0]


def train_with_data(
    run: RunConfig, run_dir: Path, resume: bool, log_to: Sequence[str] = ()
) -> tuple[Policy, DemoDataset]:
    """`train`, also giving back the dataset it trained on."""
    demos = read_demos(run)
    dim, shapes = demos.action_dim, demos.obs_shapes
    # An unknown policy or a bad field of its config is refused before anything is written.
    policy_config(run.policy, run.preset, dim, shapes, num_tasks=1, **run.policy_config)
    with started(run, run_dir, resume):
        embs = task_embeddings(run, run.tasks, run_dir)
        if embs is not None:
            task = {"task_emb_dim": len(next(iter(embs.values())))}
        else:
            task = {"num_tasks": len(demos.task_ids)}
        # The initial weights are a function of the seed, as the batches are.
        torch.manual_seed(next(iter(run.stages.values())).seed if run.stages else 0)
        policy = make_policy(run.policy, run.preset, dim, shapes, **task, **run.policy_config)
        dataset = load_dataset(run, policy, embs, demos)
        if run.normalize_actions or (run.normalize_actions is None and run.is_lerobot):
            if demos.lerobot is not None:
                low, high = demos.lerobot.action_range()
            else:
                low, high = dataset.actions.amin(0).tolist(), dataset.actions.amax(0).tolist()
            policy.set_action_range(low, high)
            dataset.normalize_actions(policy.normalize_actions)
        policy.set_obs_stats(_obs_stats(dataset, demos))
    with run_tracker(run_dir, run, log_to) as tracker:
        for stage in policy.training_stages:
            _run_stage(policy, stage, run, dataset, run_dir, resume, tracker)
    save_policy(policy, run_dir)
    return policy, dataset


def finetune(
    run: RunConfig, run_dir: str | Path, resume: bool = False, log_to: Sequence[str] = ()
) -> Policy:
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
        # LeRobot data: the pretrained run's feature names (the policy's keys are derived).
        obs_keys=pretrained.obs_keys if run.is_lerobot else tuple(policy.config.obs_shapes),
        image_size=pretrained.image_size,
        text_encoder=pretrained.text_encoder,
        text_model=pretrained.text_model,
        stages={policy.finetune_stage: next(iter(run.stages.values()))},
    )
    for name in ("decoder_loss_weight", "finetune_decoder"):
        value = getattr(run, name)
        if value is not None:
            if not hasattr(policy.config, name):
                raise ValueError(f"{name} is a QueST setting; {run.policy} has no {name}")
            setattr(policy.config, name, value)  # saved with the fine-tuned policy
    demos = read_demos(run)
    with started(run, run_dir, resume):
        embs = task_embeddings(run, run.tasks, run_dir)
        dataset = load_dataset(run, policy, embs, demos)
    with run_tracker(run_dir, run, log_to) as tracker:
        _run_stage(policy, policy.finetune_stage, run, dataset, run_dir, resume, tracker)
    save_policy(policy, run_dir)
    return policy


def eval_folder(
    run_dir: str | Path,
    run: RunConfig,
    config: EvalConfig,
    tasks: tuple[str, ...] | None = None,
    policy_config: dict[str, Any] | None = None,
    best_checkpoint: bool = False,
) -> Path:
    """runs/<name>/eval/<settings>: one folder per evaluation setting, so that no result
    overwrites another (e.g. 50ep_seed1, 50ep_seed1_execution_horizon=2_best-checkpoint)."""
    # LeRobot data (no simulator): action errors on windows of the demonstrations.
    size = f"offline{config.windows}w" if run.is_lerobot else f"{config.episodes}ep"
    parts = [size, f"seed{config.seed}"]
    if tasks is not None and tuple(tasks) != tuple(run.tasks):
        joined = ",".join(tasks)
        digest = hashlib.sha256(joined.encode()).hexdigest()[:8]
        parts.append(f"tasks-{joined if len(joined) <= 40 else digest}")
    defaults = EvalConfig()
    if not run.is_lerobot:
        parts += _rollout_parts(config, defaults)
    if config.inference_precision != defaults.inference_precision:
        parts.append(config.inference_precision)
    parts += [f"{k}={v}" for k, v in sorted((policy_config or {}).items())]
    if best_checkpoint:
        parts.append("best-checkpoint")
    return Path(run_dir) / "eval" / "_".join(parts)


def _rollout_parts(config: EvalConfig, defaults: EvalConfig) -> list[str]:
    parts = [f"max{config.max_steps}steps"] if config.max_steps is not None else []
    layout = (config.envs_per_task, config.max_envs, config.env_groups)
    if layout != (defaults.envs_per_task, defaults.max_envs, defaults.env_groups):
        # They decide the order of the policy's random draws, hence the episodes.
        parts.append(f"envs{config.envs_per_task}x{config.max_envs}g{config.env_groups}")
    if config.env_workers > 1:  # each worker's share of the tasks has its own slots
        parts.append(f"workers{config.env_workers}")
    return parts


def latest_eval(run_dir: str | Path) -> dict:
    """The eval_info of a run's most recent evaluation (eval/latest.json names its folder)."""
    pointer = Path(run_dir) / "eval" / "latest.json"
    if not pointer.is_file():
        raise FileNotFoundError(f"{run_dir} has not been evaluated yet (no {pointer})")
    return read_json(Path(run_dir) / "eval" / read_json(pointer)["folder"] / "eval_info.json")


def _mark_latest(out_dir: Path) -> None:
    if process_state().is_main_process:
        text = json.dumps({"folder": out_dir.name}) + "\n"
        atomic_write_text(out_dir.parent / "latest.json", text)


def with_inference_settings(policy: Policy, settings: dict[str, Any] | None) -> Policy:
    """The policy with fields of its config replaced for inference (execution_horizon,
    top_k, greedy, …), checked by the config as at construction."""
    if settings:
        unknown = sorted(set(settings) - {f.name for f in fields(policy.config)})
        if unknown:
            raise ValueError(f"{type(policy.config).__name__} has no field(s) {unknown}")
        policy.config = replace(policy.config, **settings)
    return policy


def evaluate_run(
    run_dir: str | Path,
    config: EvalConfig,
    tasks: tuple[str, ...] | None = None,
    policy_config: dict[str, Any] | None = None,
    log_to: Sequence[str] = (),
) -> dict:
    run = load_run_config(run_dir)
    policy = with_inference_settings(load_policy(Path(run_dir) / "policy"), policy_config)
    out = eval_folder(run_dir, run, config, tasks, policy_config)
    info = evaluate_policy(policy, run, Path(run_dir), config, tasks, out)
    _mark_latest(out)
    with run_tracker(Path(run_dir), run, log_to) as tracker:
        tracker.log_eval(out.name, info, out / "videos")
    return info


def evaluate_policy(
    policy: Policy,
    run: RunConfig,
    run_dir: Path,
    config: EvalConfig,
    tasks: tuple[str, ...] | None = None,
    out_dir: Path | None = None,
) -> dict:
    """Roll the policy out on the run's benchmark (or on other `tasks` of it); LeRobot data
    (no simulator): the action errors on its windows (`action_errors`)."""
    tasks = tasks or run.tasks
    if run.is_lerobot:
        run = replace(run, tasks=tuple(tasks))
        dataset = load_dataset(run, policy, task_embeddings(run, run.tasks, run_dir))
        info = action_errors(policy, dataset, config.windows, config.seed)
        if out_dir is not None and process_state().is_main_process:
            write_report(info, out_dir)
        return info
    keys = tuple(policy.config.obs_shapes)
    if run.is_libero:
        envs: Envs = LiberoEnvs(run.suite, keys, run.image_size)
    else:
        envs = MetaWorldEnvs(keys, run.image_size, config.seed)
    embs = task_embeddings(run, tasks, run_dir)
    return rollout(policy, envs, tasks, task_ids(run.suite), config, out_dir, embs)


def evaluate_checkpoints(
    run_dir: str | Path,
    config: EvalConfig,
    tasks: tuple[str, ...] | None = None,
    policy_config: dict[str, Any] | None = None,
    log_to: Sequence[str] = (),
) -> dict:
    """Evaluate every checkpoint of a run's last stage; eval_info of the best one, with
    each checkpoint's mean success under `checkpoints` (the paper's few-shot reporting:
    the best of 10 evenly spaced checkpoints)."""
    run_dir = Path(run_dir)
    run = load_run_config(run_dir)
    stage = list(run.stages)[-1]
    found = complete_checkpoints(run_dir / stage / "checkpoints")
    if not found:
        raise FileNotFoundError(f"no checkpoints in {run_dir / stage / 'checkpoints'}")
    folder = eval_folder(run_dir, run, config, tasks, policy_config, best_checkpoint=True)
    infos = {}
    for checkpoint in found:
        out = folder / "checkpoints" / checkpoint.name
        if (out / "eval_info.json").is_file():  # evaluated before an interruption
            infos[checkpoint.name] = read_json(out / "eval_info.json")
            continue
        policy = with_inference_settings(load_policy(checkpoint), policy_config)
        infos[checkpoint.name] = evaluate_policy(policy, run, run_dir, config, tasks, out)
    best = max(infos, key=lambda k: _score(infos[k]))
    info = {**infos[best], "best_checkpoint": best}
    info["checkpoints"] = {k: v["overall"][_SCORE[v.get("mode")]] for k, v in infos.items()}
    if process_state().is_main_process:
        write_report(info, folder)
    _mark_latest(folder)
    with run_tracker(run_dir, run, log_to) as tracker:
        tracker.log_eval(folder.name, info, folder / "checkpoints" / best / "videos")
    return info


# What picks the best checkpoint: success in a simulator, else the offline action error.
_SCORE = {None: "mean_task_pc_success", "offline": "l1_executed"}


def _score(info: dict) -> float:
    value = info["overall"][_SCORE[info.get("mode")]]
    return -value if info.get("mode") == "offline" else value


def last_metrics(run_dir: Path, stage: str) -> dict:
    """The last logged row of a stage: its step and training time (resumes included)."""
    lines = (run_dir / stage / "metrics.jsonl").read_text().splitlines()
    return json.loads(lines[-1])
