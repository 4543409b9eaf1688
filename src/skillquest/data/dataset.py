"""Demonstration windows: for every step, the next T actions and the last h observations.

Actions past the end of an episode repeat its last action and are flagged in
`action_is_pad`; observations before its start repeat its first one. Everything is held in
memory as one array per key, so a batch is a few gathers (`DemoDataset.batch`).

Files in the robomimic layout: ours (MetaWorld, `data.attrs['task']`, images (T, 3, H, W))
and the official LIBERO ones (`<task>_demo.hdf5`, images (T, H, W, 3), turned channels-first
here; the instruction of a task comes from the benchmark, as in the reference code).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import Tensor


class DemoDataset:
    def __init__(
        self,
        files: Sequence[str | os.PathLike[str]],
        obs_keys: Sequence[str],
        task_ids: Mapping[str, int],
        sequence_length: int = 32,
        obs_history: int = 1,
        num_demos: int | None = None,
        demo_indices: Sequence[int] | None = None,
        task_embs: Mapping[str, Tensor] | None = None,
    ) -> None:
        """`files`: one HDF5 file per task (`data/demo_i/...`); `task_ids`: the task-id of
        each file's task (see `task_name`); `num_demos`: use only the first n demos of each
        file (e.g. 5 for few-shot), or `demo_indices`: those demos (`demo_<i>`);
        `task_embs`: an embedding per task (e.g. of its instruction), put in every batch
        as `task_emb`."""
        if num_demos is not None and demo_indices is not None:
            raise ValueError("give num_demos or demo_indices, not both")
        if not files:
            raise ValueError("no demonstration files given")
        groups = []
        for file in files:
            task, episodes = _read_file(Path(file), tuple(obs_keys), num_demos, demo_indices)
            groups.append((str(file), task, episodes))
        self._build(groups, obs_keys, task_ids, sequence_length, obs_history, task_embs)

    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[tuple[str, np.ndarray, dict[str, np.ndarray]]],
        obs_keys: Sequence[str],
        task_ids: Mapping[str, int],
        sequence_length: int = 32,
        obs_history: int = 1,
        task_embs: Mapping[str, Tensor] | None = None,
        source: str = "episodes",
    ) -> DemoDataset:
        """The windows of in-memory episodes, (task, actions (T, A), obs {key: (T, ...)})
        each, e.g. those of a LeRobot dataset (skillquest.data.lerobot); `source` names
        them in errors."""
        if not episodes:
            raise ValueError(f"{source}: no episodes")
        self = cls.__new__(cls)
        groups = [(source, task, [(actions, obs)]) for task, actions, obs in episodes]
        self._build(groups, obs_keys, task_ids, sequence_length, obs_history, task_embs)
        return self

    def _build(
        self,
        groups: Sequence[tuple[str, str, list[tuple[np.ndarray, dict[str, np.ndarray]]]]],
        obs_keys: Sequence[str],
        task_ids: Mapping[str, int],
        sequence_length: int,
        obs_history: int,
        task_embs: Mapping[str, Tensor] | None,
    ) -> None:
        """One array per key from (source, task, episodes) groups."""
        self.obs_keys = tuple(obs_keys)
        self.sequence_length = sequence_length
        self.obs_history = obs_history
        actions, obs, task_of_step, starts, ends = [], {k: [] for k in self.obs_keys}, [], [], []
        self.tasks: list[str] = []
        offset = 0
        for source, task, episodes in groups:
            if task not in task_ids:
                raise ValueError(
                    f"{source}: task {task!r} has no task id (known: {sorted(task_ids)})"
                )
            if task_embs is not None and task not in task_embs:
                raise ValueError(f"{source}: no task embedding for task {task!r}")
            if task not in self.tasks:
                self.tasks.append(task)
            for ep_actions, ep_obs in episodes:
                if actions and ep_actions.shape[1] != actions[0].shape[1]:
                    raise ValueError(
                        f"{source}: actions are {ep_actions.shape[1]}-d, other episodes' are "
                        f"{actions[0].shape[1]}-d"
                    )
                n = len(ep_actions)
                actions.append(ep_actions)
                for key in self.obs_keys:
                    if key not in ep_obs:
                        raise KeyError(f"{source}: no observation {key!r} (has {sorted(ep_obs)})")
                    obs[key].append(ep_obs[key])
                task_of_step.append(np.full(n, task_ids[task], dtype=np.int64))
                starts.append(np.full(n, offset, dtype=np.int64))
                ends.append(np.full(n, offset + n - 1, dtype=np.int64))
                offset += n
        self.actions = torch.from_numpy(np.concatenate(actions)).float()
        self.obs = {k: torch.from_numpy(np.concatenate(v)) for k, v in obs.items()}
        self.task_id = torch.from_numpy(np.concatenate(task_of_step))
        self.episode_start = torch.from_numpy(np.concatenate(starts))
        self.episode_end = torch.from_numpy(np.concatenate(ends))
        self.num_episodes = len(actions)
        self.task_ids = {t: task_ids[t] for t in self.tasks}
        # One row per task id, so that a batch's embeddings are one gather.
        self.task_embs = None
        if task_embs is not None:
            rows = {task_ids[t]: torch.as_tensor(task_embs[t]).float() for t in self.tasks}
            self.task_embs = torch.zeros(max(rows) + 1, len(next(iter(rows.values()))))
            for i, emb in rows.items():
                self.task_embs[i] = emb

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape[1:]) for k, v in self.obs.items()}

    def batch(self, index: Tensor) -> dict:
        """The windows starting at the global steps `index` (B,), in the batch format."""
        t = torch.arange(self.sequence_length)
        future = index[:, None] + t
        end = self.episode_end[index][:, None]
        past = index[:, None] - (self.obs_history - 1) + torch.arange(self.obs_history)
        past = torch.maximum(past, self.episode_start[index][:, None])
        batch = {
            "obs": {k: v[past] for k, v in self.obs.items()},
            "actions": self.actions[torch.minimum(future, end)],
            "action_is_pad": future > end,
            "task_id": self.task_id[index],
        }
        if self.task_embs is not None:
            batch["task_emb"] = self.task_embs[batch["task_id"]]
        return batch

    def normalize_actions(self, normalize: Callable[[Tensor], Tensor]) -> None:
        """Replace the actions by `normalize(actions)` (a policy's `normalize_actions`)."""
        self.actions = normalize(self.actions)

    def fingerprint(self) -> str:
        """A digest of what the windows' actions are made of (actions, episode bounds, T)."""
        digest = hashlib.sha256(str(self.sequence_length).encode())
        for tensor in (self.actions, self.episode_start, self.episode_end):
            digest.update(tensor.contiguous().view(torch.uint8).numpy())
        return digest.hexdigest()

    def obs_stats(self) -> dict[str, dict[str, Tensor]]:
        """Per-key mean and standard deviation of the low-dimensional observations."""
        stats = {}
        for key, value in self.obs.items():
            if value.ndim == 2:
                value = value.double()
                stats[key] = {"mean": value.mean(0).float(), "std": value.std(0).float()}
        return stats


def _open_demo_file(path: Path) -> h5py.File:
    """The demonstration file open for reading; a missing or unreadable one is named."""
    if not path.is_file():
        raise FileNotFoundError(f"demonstration file {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path} is not a readable HDF5 file (truncated or corrupt?): {e}") from e


def check_files(files: Sequence[str | os.PathLike[str]], obs_keys: Sequence[str]) -> None:
    """What a run checks before it writes anything: every file exists, is HDF5 with
    data/demo_*, and its first demo has the observation keys (the full read comes later)."""
    if not files:
        raise ValueError("no demonstration files given")
    for file in map(Path, files):
        with _open_demo_file(file) as f:
            demos = sorted(k for k in f.get("data", {}) if k.startswith("demo_"))
            if not demos:
                raise ValueError(f"{file}: no data/demo_i groups")
            have = sorted(f["data"][demos[0]].get("obs", {}))
        missing = [k for k in obs_keys if k not in have]
        if missing:
            raise ValueError(f"{file}: data/{demos[0]}/obs has no {missing} (it has {have})")


def task_name(path: str | os.PathLike[str]) -> str:
    """The task of a demonstration file: `data.attrs['task']`, else its file name (LIBERO's
    `<task>_demo.hdf5` gives `<task>`)."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        return _task_of(path, f["data"])


def _task_of(path: Path, data: h5py.Group) -> str:
    if "task" in data.attrs:
        return str(data.attrs["task"])
    return path.stem.removesuffix("_demo")


def _channels_first(value: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) images (LIBERO's layout) as (T, 3, H, W); other arrays unchanged."""
    if value.ndim == 4 and value.shape[-1] == 3 and value.shape[1] != 3:
        return np.ascontiguousarray(value.transpose(0, 3, 1, 2))
    return value


def _read_file(
    path: Path,
    obs_keys: tuple[str, ...],
    num_demos: int | None,
    demo_indices: Sequence[int] | None = None,
) -> tuple[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]]:
    with _open_demo_file(path) as f:
        if "data" not in f:
            raise KeyError(f"{path}: no 'data' group (expected data/demo_i/...)")
        data = f["data"]
        task = _task_of(path, data)
        names = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))
        if demo_indices is not None:
            missing = [i for i in demo_indices if f"demo_{i}" not in data]
            if missing:
                raise ValueError(f"{path}: no demos {missing} in data/ (it has {len(names)})")
            names = [f"demo_{i}" for i in demo_indices]
        if num_demos is not None:
            if len(names) < num_demos:
                raise ValueError(f"{path}: {len(names)} demos, fewer than the {num_demos} asked")
            names = names[:num_demos]
        if not names:
            raise ValueError(f"{path}: no demos in data/")
        episodes = []
        for name in names:
            demo = data[name]
            try:
                actions = np.asarray(demo["actions"], dtype=np.float32)
                obs = {}
                for key in obs_keys:
                    if key not in demo["obs"]:
                        raise KeyError(
                            f"{path}: data/{name}/obs has no {key!r} (it has {sorted(demo['obs'])})"
                        )
                    obs[key] = _channels_first(np.asarray(demo["obs"][key]))
            except OSError as e:
                raise ValueError(f"{path}: data/{name} cannot be read (truncated?): {e}") from e
            if actions.ndim != 2 or not np.isfinite(actions).all():
                raise ValueError(f"{path}: data/{name}/actions is not a finite (T, A) array")
            for key, value in obs.items():
                if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
                    step = int(np.argwhere(~np.isfinite(value))[0][0])
                    raise ValueError(
                        f"{path}: data/{name}/obs/{key} is not finite (first at step {step})"
                    )
                if len(value) != len(actions):
                    raise ValueError(
                        f"{path}: data/{name}/obs/{key} has {len(value)} steps, "
                        f"actions {len(actions)}"
                    )
            episodes.append((actions, obs))
    return task, episodes
