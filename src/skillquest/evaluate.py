"""Batched evaluation on MetaWorld and LIBERO: many episodes at once, one policy call per
step for all live envs; per-task success, `eval_info.json` and a markdown table.

MetaWorld: episode e of a task starts from the layout of seed `episode_seed(eval_seed, e)`,
so the same seed gives the same layouts whatever the batch composition, and the evaluation
layouts differ from the collection ones (collection seed 0, evaluation seed 1 by default).
LIBERO: episode e starts from the suite's shipped initial state e, as in the reference.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from skillquest.configs import EvalConfig
from skillquest.data.collect import episode_seed
from skillquest.data.dataset import DemoDataset
from skillquest.envs import libero as lb
from skillquest.envs import metaworld as mw
from skillquest.envs.episodes import Envs, GroupState, Plan, make_runner
from skillquest.policies.base import Policy, eval_mode
from skillquest.serialization import atomic_write_text


@dataclass
class MetaWorldEnvs:
    """Episode e of a task starts from the layout of seed `episode_seed(seed, e)`."""

    obs_keys: tuple[str, ...]
    image_size: int = 128
    seed: int = 1
    max_steps: int = mw.MAX_EPISODE_STEPS
    upside_down: bool = False

    def make(self, task: str) -> Any:
        return mw.make_env(task, self.seed, self.obs_keys, self.image_size)

    def reset(self, env: Any, task: str, episode: int) -> dict[str, np.ndarray]:
        state = mw.reset(env, episode_seed(self.seed, episode))
        return mw.observe(env, state, self.obs_keys)

    def step(self, env: Any, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        state, _, _, truncated, info = env.step(action)
        return mw.observe(env, state, self.obs_keys), bool(info["success"]), bool(truncated)

    def close(self, env: Any) -> None:
        mw.close(env)


@dataclass
class LiberoEnvs:
    """Episode e of a task starts from the suite's shipped initial state e (mod 50)."""

    suite: str
    obs_keys: tuple[str, ...]
    image_size: int = 128
    max_steps: int = lb.MAX_EPISODE_STEPS
    upside_down: bool = True

    def make(self, task: str) -> Any:
        return lb.make_env(self.suite, task, self.obs_keys, self.image_size)

    def reset(self, env: Any, task: str, episode: int) -> dict[str, np.ndarray]:
        states = lb.init_states(self.suite, task)
        raw = lb.reset(env, states[episode % len(states)])
        return lb.observe(raw, self.obs_keys)

    def step(self, env: Any, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        raw, success = lb.step(env, action)
        return lb.observe(raw, self.obs_keys), success, False

    def close(self, env: Any) -> None:
        lb.close(env)


def evaluate_metaworld(
    policy: Policy,
    tasks: Sequence[str],
    task_ids: dict[str, int],
    config: EvalConfig,
    out_dir: str | Path | None = None,
) -> dict:
    """Roll out `config.episodes` episodes per MetaWorld task; returns (and writes) eval_info."""
    shapes = policy.config.obs_shapes
    envs = MetaWorldEnvs(tuple(shapes), _image_size(shapes), config.seed)
    return rollout(policy, envs, tasks, task_ids, config, out_dir)


def _image_size(shapes: dict[str, tuple[int, ...]]) -> int:
    sizes = [s[-1] for s in shapes.values() if len(s) == 3]
    return sizes[0] if sizes else 128


def rollout(
    policy: Policy,
    envs: Envs,
    tasks: Sequence[str],
    task_ids: dict[str, int],
    config: EvalConfig,
    out_dir: str | Path | None = None,
    task_embs: dict[str, torch.Tensor] | None = None,
) -> dict:
    """Many episodes at once: one batched policy call per group of envs and step, the env
    steps of one group overlapping the policy's call for the next (skillquest.envs.episodes).
    `task_embs` (per task) go into the batch as `task_emb` for language-conditioned
    policies. Under torch.distributed every process takes every N-th task, and the results
    are gathered into one eval_info (written, with videos, by process 0)."""
    rank, world = _process()
    everything = list(tasks)
    tasks = everything[rank::world]
    shapes = policy.config.obs_shapes
    image_keys = [k for k in shapes if len(shapes[k]) == 3]
    plan = Plan(
        tasks=tasks,
        task_ids=task_ids,
        episodes=config.episodes,
        envs_per_task=config.envs_per_task,
        max_envs=config.max_envs,
        groups=config.env_groups,
        max_steps=config.max_steps or envs.max_steps,
        obs_keys=tuple(shapes),
        history=policy.config.obs_history,
        video_key=image_keys[0] if image_keys and rank == 0 else None,
        videos=config.videos,
        out_dir=Path(out_dir) if out_dir is not None else None,
        write_video=write_video,
    )
    embedding = {task_ids[t]: e for t, e in (task_embs or {}).items()}
    policy = policy.for_inference(config.inference_precision)
    policy.eval()
    torch.manual_seed(config.seed)  # the policy's sampling, so that a rerun is identical
    threads = torch.get_num_threads()
    if config.env_workers > 1:
        torch.set_num_threads(1)  # the cores are the workers'; the policy's share is small
    began = time.perf_counter()
    runner = make_runner(envs, plan, config.env_workers)
    policy_s = 0.0
    try:
        states = runner.start()
        queues: list[Any] = [None] * runner.num_groups
        in_flight = [False] * runner.num_groups
        total = len(tasks) * config.episodes
        with tqdm(total=total, desc="evaluate", unit="episode", disable=rank != 0) as bar:
            while True:
                for g in range(runner.num_groups):
                    if in_flight[g]:
                        states[g] = runner.result(g)
                        in_flight[g] = False
                        bar.update(states[g].finished)
                    if not states[g].active.any():
                        continue
                    t0 = time.perf_counter()
                    policy.set_queue_state(queues[g])
                    actions = _act(policy, states[g], embedding)
                    queues[g] = policy.queue_state()
                    policy_s += time.perf_counter() - t0
                    runner.submit(g, actions)
                    in_flight[g] = True
                if not any(in_flight):
                    break
        results, env_steps, env_s = runner.close()
    except BaseException:
        runner.terminate()
        raise
    finally:
        policy.reset()
        torch.set_num_threads(threads)
    elapsed = time.perf_counter() - began
    if world > 1:
        shares: list[Any] = [None] * world
        torch.distributed.all_gather_object(shares, (results, env_steps, policy_s, env_s))
        results = {t: r for share in shares for t, r in share[0].items()}
        env_steps = sum(share[1] for share in shares)
        policy_s, env_s = sum(sh[2] for sh in shares), sum(sh[3] for sh in shares)
    info = eval_info({t: results[t] for t in everything}, task_ids)
    info["overall"].update(
        eval_s=round(elapsed, 2),
        env_steps=env_steps,
        env_steps_per_s=round(env_steps / elapsed, 1),
        policy_s=round(policy_s, 2),
        env_s=round(env_s, 2),
        # Of the policy + env time; with the worker the two overlap, so both can be large.
        policy_share=round(policy_s / max(policy_s + env_s, 1e-9), 3),
        config=asdict(config),
    )
    if out_dir is not None and rank == 0:
        write_report(info, Path(out_dir))
    return info


def _act(policy: Policy, state: GroupState, embedding: dict[int, torch.Tensor]) -> np.ndarray:
    """One action per row of a group; rows that began an episode get a fresh plan."""
    if state.restarted.any():
        policy.reset(torch.from_numpy(state.restarted))
    task_id = torch.from_numpy(state.task_id)
    batch: dict[str, Any] = {
        "obs": {k: torch.from_numpy(v) for k, v in state.obs.items()},
        "task_id": task_id,
    }
    if embedding:
        default = next(iter(embedding.values()))
        batch["task_emb"] = torch.stack([embedding.get(int(i), default) for i in task_id])
    actions = policy.select_action(batch, active=torch.from_numpy(state.active))
    return actions.float().cpu().numpy()


def _process() -> tuple[int, int]:
    """(rank, world size) under torch.distributed, else (0, 1)."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@torch.no_grad()
@torch.no_grad()
def action_errors(policy: Policy, dataset: DemoDataset, windows: int = 256, seed: int = 1) -> dict:
    """Without a simulator (a robot's own data): how far the policy's action chunks are
    from the demonstrations' next actions, per task, in the data's units. L1 per action
    dimension over the executed T_a actions and over the whole chunk, padded steps left
    out, on `windows` windows per task drawn with `seed`. `dataset`: a DemoDataset in the
    policy's units (`load_dataset`)."""
    policy = policy.eval()
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # the policy's sampling
    names = {i: t for t, i in dataset.task_ids.items()}
    per_task = []
    for task_id in torch.unique(dataset.task_id).tolist():
        rows = (dataset.task_id == task_id).nonzero().squeeze(1)
        rows = rows[torch.randperm(len(rows), generator=generator)][:windows]
        batch = dataset.batch(rows)
        predicted = policy.predict_action_chunk(batch).float()
        target = policy.unnormalize_actions(batch["actions"])
        n = min(predicted.shape[1], target.shape[1])
        error = (predicted[:, :n] - target[:, :n]).abs().mean(-1)
        keep = ~batch["action_is_pad"][:, :n]
        executed = min(policy.execution_horizon, n)
        per_task.append(
            {
                "task": names[task_id],
                "task_id": task_id,
                "windows": len(rows),
                "l1_executed": round(float(error[:, :executed][keep[:, :executed]].mean()), 6),
                "l1_chunk": round(float(error[keep].mean()), 6),
            }
        )
    overall = {
        k: round(float(np.mean([t[k] for t in per_task])), 6) for k in ("l1_executed", "l1_chunk")
    }
    return {
        "mode": "offline",
        "per_task": per_task,
        "overall": {**overall, "windows": sum(t["windows"] for t in per_task)},
        "eval": {"windows": windows, "seed": seed},
    }


def errors_table(info: dict) -> str:
    """Markdown table of an offline evaluation (`action_errors`)."""
    lines = ["| task | L1 executed actions | L1 whole chunk | windows |", "|---|---|---|---|"]
    for t in info["per_task"]:
        lines.append(
            f"| {t['task']} | {t['l1_executed']:.4f} | {t['l1_chunk']:.4f} | {t['windows']} |"
        )
    o = info["overall"]
    lines.append(
        f"| **mean over tasks** | **{o['l1_executed']:.4f}** | **{o['l1_chunk']:.4f}** | "
        f"{o['windows']} |"
    )
    return "\n".join(lines) + "\n"


def chunk_latency_ms(policy: Policy, batch: dict, repeats: int = 50, warmup: int = 3) -> float:
    """Median wall time of one `predict_action_chunk` call on `batch`, in milliseconds."""
    times = []
    with eval_mode(policy):
        for i in range(warmup + repeats):
            start = time.perf_counter()
            policy.predict_action_chunk(batch)
            if i >= warmup:
                times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """(3, H, W) uint8 frames → mp4 (needs the `video` extra: imageio with ffmpeg)."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - the mp4 writer imageio needs
    except ImportError as e:
        raise ImportError("mp4 videos need imageio-ffmpeg: pip install 'skillquest[video]'") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, [f.transpose(1, 2, 0) for f in frames], fps=fps)


def eval_info(results: dict[str, list[tuple[bool, int]]], task_ids: dict[str, int]) -> dict:
    """LeRobot-shaped summary: per task (successes, pc_success) and overall."""
    per_task = []
    for task, episodes in results.items():
        successes = [s for s, _ in episodes]
        per_task.append(
            {
                "task": task,
                "task_id": task_ids[task],
                "metrics": {"successes": successes, "episode_lengths": [n for _, n in episodes]},
                # Rounded: 100 * 29/50 is 57.99999999999999 in binary floating point.
                "pc_success": round(100.0 * float(np.mean(successes)), 6)
                if successes
                else float("nan"),
                "n_episodes": len(successes),
            }
        )
    all_successes = [s for t in per_task for s in t["metrics"]["successes"]]
    return {
        "per_task": per_task,
        "overall": {
            "pc_success": round(100.0 * float(np.mean(all_successes)), 6),
            "mean_task_pc_success": round(float(np.mean([t["pc_success"] for t in per_task])), 6),
            "n_episodes": len(all_successes),
        },
    }


def write_report(info: dict, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(info, indent=2, allow_nan=False)  # NaN is not JSON: never write it
    atomic_write_text(out_dir / "eval_info.json", text + "\n")
    table = errors_table(info) if info.get("mode") == "offline" else results_table([info])
    atomic_write_text(out_dir / "results.md", table)


def results_table(infos: Sequence[dict]) -> str:
    """Markdown table of success per task and overall; mean ± standard error over runs."""

    def cell(values: list[float]) -> str:
        if len(values) == 1:
            return f"{values[0]:.1f}"
        sem = float(np.std(values, ddof=1)) / math.sqrt(len(values))
        return f"{np.mean(values):.1f} ± {sem:.1f}"

    tasks = [t["task"] for t in infos[0]["per_task"]]
    runs = f" ({len(infos)} runs)" if len(infos) > 1 else ""
    lines = [f"| task | success %{runs} | episodes |", "|---|---|---|"]
    for i, task in enumerate(tasks):
        values = [info["per_task"][i]["pc_success"] for info in infos]
        lines.append(f"| {task} | {cell(values)} | {infos[0]['per_task'][i]['n_episodes']} |")
    mean = [info["overall"]["mean_task_pc_success"] for info in infos]
    lines.append(
        f"| **mean over tasks** | **{cell(mean)}** | {infos[0]['overall']['n_episodes']} |"
    )
    return "\n".join(lines) + "\n"


def comparison_table(
    infos: dict[str, dict], extra_rows: dict[str, dict[str, str]] | None = None
) -> str:
    """Markdown table with one column per named eval_info: success per task, the mean, then
    `extra_rows` (row label -> cell per name)."""
    names = list(infos)
    tasks = [t["task"] for t in infos[names[0]]["per_task"]]
    for name in names[1:]:
        if [t["task"] for t in infos[name]["per_task"]] != tasks:
            raise ValueError(f"{name} was evaluated on other tasks than {names[0]}")
    lines = ["| task | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i, task in enumerate(tasks):
        cells = [f"{infos[n]['per_task'][i]['pc_success']:.1f}" for n in names]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [f"**{infos[n]['overall']['mean_task_pc_success']:.1f}**" for n in names]
    lines.append("| **mean over tasks** | " + " | ".join(means) + " |")
    for label, cells in (extra_rows or {}).items():
        lines.append(f"| {label} | " + " | ".join(cells[n] for n in names) + " |")
    return "\n".join(lines) + "\n"
