"""Expert demonstrations for MetaWorld: scripted experts with Gaussian action noise, one HDF5
file per task in the robomimic/LIBERO layout.

    <out>/<task>.hdf5
      data/                 attrs: env_name, task, seed, noise, num_demos, obs_keys, complete
        demo_<i>/           attrs: episode_seed, layout (the initial layout vector), num_samples
          actions (T, 4)  obs/<key> (T, ...)  rewards (T,)  dones (T,)  success (T,)

Parallel over tasks in worker processes (env classes cannot be pickled, so each worker
builds its own), reproducible from one seed, resumable: a task's file appears only once it
is complete (written as <task>.hdf5.partial, then renamed); partial files are redone.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from skillquest.envs import metaworld as mw
from skillquest.processes import die_with_parent
from skillquest.serialization import atomic_write_text


@dataclass
class CollectConfig:
    tasks: tuple[str, ...]
    out_dir: str
    num_demos: int = 100
    noise: float = 0.2
    seed: int = 0
    obs_keys: tuple[str, ...] = ("obs_gt", "robot_state")  # and <camera>_rgb for images
    image_size: int = 128
    successful_only: bool = True
    max_attempts_factor: int = 3  # give up on a task after this many attempts per demo
    workers: int = 2


def episode_seed(seed: int, attempt: int) -> int:
    """Layout seed of an attempt; evaluation uses other seeds, hence other layouts."""
    return seed * 1_000_003 + attempt


def run_episode(env, policy, seed: int, noise: float, keys: tuple[str, ...]) -> dict:
    """One noisy expert episode; ends at the first success or after 500 steps."""
    rng = np.random.default_rng([seed, 1])
    state = mw.reset(env, seed)
    initial_layout = mw.layout(env)
    observed, actions, rewards, successes = [], [], [], []
    for _ in range(mw.MAX_EPISODE_STEPS):
        action = policy.get_action(state)
        action = np.clip(action + rng.normal(0.0, noise, action.shape), -1.0, 1.0)
        observed.append(mw.observe(env, state, keys))
        state, reward, _, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        successes.append(bool(info["success"]))
        if info["success"] or truncated:
            break
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    return {
        "obs": {k: np.stack([o[k] for o in observed]) for k in keys},
        "actions": np.asarray(actions, dtype=np.float32),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "dones": dones,
        "success": np.asarray(successes, dtype=bool),
        "layout": initial_layout,
    }


def _file_matches(path: Path, config: CollectConfig, task: str) -> bool:
    """Whether an existing file is a complete collection with these settings."""
    try:
        with h5py.File(path, "r") as f:
            a = f["data"].attrs
            saved = (
                a["task"],
                int(a["num_demos"]),
                float(a["noise"]),
                int(a["seed"]),
                tuple(a["obs_keys"]),
                int(a["image_size"]),
                bool(a["successful_only"]),
            )
            wanted = (
                task,
                config.num_demos,
                config.noise,
                config.seed,
                tuple(config.obs_keys),
                config.image_size,
                config.successful_only,
            )
            return bool(a.get("complete")) and saved == wanted
    except (OSError, KeyError):
        return False


_progress: Any = None  # a worker's queue of collected-demo counts, set by _init_worker


def _init_worker(progress: Any) -> None:
    """Pool initializer: the progress queue (inherited through fork); the worker dies with
    the collecting process, so that a killed `collect` leaves no orphans."""
    global _progress
    _progress = progress
    die_with_parent()


def _open_partial(partial: Path) -> h5py.File:
    try:
        return h5py.File(partial, "w")
    except BlockingIOError as e:
        raise FileExistsError(
            f"{partial} is being written by another process (a collect into the same folder "
            "is running); wait for it to end or choose another output folder"
        ) from e


def collect_task(task: str, config: CollectConfig) -> str:
    out = Path(config.out_dir) / f"{task}.hdf5"
    partial = out.with_name(out.name + ".partial")
    env = mw.make_env(task, config.seed, config.obs_keys, config.image_size)
    policy = mw.expert(task)
    kept, attempt = 0, 0
    max_attempts = config.max_attempts_factor * config.num_demos
    with _open_partial(partial) as f:
        data = f.create_group("data")
        while kept < config.num_demos:
            if attempt >= max_attempts:
                raise RuntimeError(
                    f"{task}: only {kept} successful demos in {attempt} attempts "
                    f"(noise {config.noise}); lower the noise or collect all episodes"
                )
            seed = episode_seed(config.seed, attempt)
            attempt += 1
            episode = run_episode(env, policy, seed, config.noise, config.obs_keys)
            if config.successful_only and not episode["success"][-1]:
                continue
            demo = data.create_group(f"demo_{kept}")
            for key, value in episode["obs"].items():
                image = value.ndim == 4  # lzf-compressed, one chunk per frame
                demo.create_dataset(
                    f"obs/{key}",
                    data=value,
                    chunks=(1, *value.shape[1:]) if image else None,
                    compression="lzf" if image else None,
                )
            for key in ("actions", "rewards", "dones", "success"):
                demo.create_dataset(key, data=episode[key])
            demo.attrs.update(
                episode_seed=seed, layout=episode["layout"], num_samples=len(episode["actions"])
            )
            kept += 1
            if _progress is not None:
                _progress.put(1)
        data.attrs.update(
            env_name=f"{task}-v3",
            task=task,
            seed=config.seed,
            noise=config.noise,
            num_demos=config.num_demos,
            attempts=attempt,
            obs_keys=list(config.obs_keys),
            image_size=config.image_size,
            successful_only=config.successful_only,
            complete=True,
        )
    mw.close(env)
    os.replace(partial, out)
    return str(out)


def collect(config: CollectConfig) -> list[Path]:
    """Collect every task of `config` not already complete in `out_dir`; returns the files."""
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for key in config.obs_keys:
        mw.obs_shape(key)  # refuses unknown keys
    tasks = mw.task_set(list(config.tasks))
    todo = []
    for task in tasks:
        path = out_dir / f"{task}.hdf5"
        if path.exists() and not _file_matches(path, config, task):
            raise FileExistsError(
                f"{path} exists but was collected with other settings (or is corrupt); "
                "remove it or choose another output folder"
            )
        if not path.exists():
            todo.append(task)
    atomic_write_text(out_dir / "collect_config.json", json.dumps(asdict(config), indent=2) + "\n")
    if todo:
        ctx = mp.get_context("fork")  # workers inherit imports; envs are built inside them
        progress = ctx.Queue()
        workers = min(config.workers, len(todo))
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_worker, initargs=(progress,)
        ) as pool:
            futures = [pool.submit(collect_task, t, config) for t in todo]
            total = len(todo) * config.num_demos
            with tqdm(total=total, desc="collect demos", unit="demo") as bar:
                done = 0
                while done < total and not all(f.done() for f in futures):
                    try:
                        done += progress.get(timeout=0.5)
                        bar.update(1)
                    except queue.Empty:
                        pass
                bar.update(total - bar.n)
            for f in futures:
                f.result()  # re-raise a worker's error
    return [out_dir / f"{t}.hdf5" for t in tasks]
