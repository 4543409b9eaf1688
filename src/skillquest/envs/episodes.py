"""The env side of batched evaluation: slots of envs running the episodes of many tasks,
stepped one group of slots at a time, in this process or in worker processes.

Groups are what lets env stepping overlap the policy: while a worker steps group A's envs,
the policy computes group B's actions. The runner is the same object in both places, and
the policy sees the same observations in the same order, so an evaluation gives the same
episodes with or without the worker. Several workers (`ShardedRunner`) each run a share
of the tasks, so that env steps use several cores; the shares change the slots, hence the
order of the policy's draws: results depend on the number of workers.

No policy is known here (envs/ knows no policy): the runner takes actions and gives
observations, `(S_g, h, ...)` arrays per key, h the policy's observation history.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from skillquest.processes import die_with_parent


class Envs(Protocol):
    """What the episodes need of a benchmark: envs per task, episode starts, steps."""

    max_steps: int
    upside_down: bool  # camera images as rendered by OpenGL; flipped for videos

    def make(self, task: str) -> Any: ...

    def reset(self, env: Any, task: str, episode: int) -> dict[str, np.ndarray]: ...

    def step(self, env: Any, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        """Observations, success, and whether the env ended the episode itself."""
        ...

    def close(self, env: Any) -> None: ...


@dataclass
class Plan:
    """Which episodes to run and how: `episodes` per task, at most `envs_per_task` envs of a
    task and `max_envs` in all alive at once, split into `groups` groups of slots."""

    tasks: Sequence[str]
    task_ids: dict[str, int]
    episodes: int
    envs_per_task: int
    max_envs: int
    groups: int
    max_steps: int
    obs_keys: tuple[str, ...]
    history: int  # observations per step the policy sees
    video_key: str | None = None  # record the first `videos` episodes of each task
    videos: int = 0
    out_dir: Path | None = None
    write_video: Callable[[Path, list], None] | None = None


@dataclass
class _Slot:
    task: str = ""
    task_id: int = -1
    env: Any = None
    episode: int = -1
    steps: int = 0
    active: bool = False
    history: deque = field(default_factory=deque)
    frames: list | None = None


@dataclass
class GroupState:
    """What the policy needs of one group after a step: its observations, task ids, which
    rows are live, which rows began a new episode, and how many episodes just ended."""

    obs: dict[str, np.ndarray]
    task_id: np.ndarray
    active: np.ndarray
    restarted: np.ndarray
    finished: int


def slot_count(plan: Plan) -> int:
    """Envs alive at once: one opening per env a task may run, at most `max_envs`."""
    return min(plan.max_envs, min(plan.envs_per_task, plan.episodes) * len(plan.tasks))


def group_count(plan: Plan) -> int:
    return min(plan.groups, slot_count(plan))


class EpisodeRunner:
    def __init__(self, envs: Envs, plan: Plan) -> None:
        self.envs, self.plan = envs, plan
        p = plan
        self.pending = {t: deque(range(p.episodes)) for t in p.tasks}
        # One opening per env a task may run at once; slots take them in task order, and a
        # slot whose task has no episodes left moves on to the next task waiting for one.
        per_task = min(p.envs_per_task, p.episodes)
        self.openings = deque(t for t in p.tasks for _ in range(per_task))
        n = slot_count(p)
        self.slots = [_Slot() for _ in range(n)]
        self.groups = [list(range(g, n, p.groups)) for g in range(group_count(p))]
        self.results: dict[str, list[tuple[bool, int]]] = {t: [] for t in p.tasks}
        self.env_steps = 0
        self.env_s = 0.0

    def _open_env(self, slot: _Slot) -> bool:
        if slot.env is not None:
            self.envs.close(slot.env)
            slot.env = None
        while self.openings and not self.pending[self.openings[0]]:
            self.openings.popleft()  # its episodes are all taken by envs already open
        if not self.openings:
            return False
        slot.task = self.openings.popleft()
        slot.task_id, slot.env = self.plan.task_ids[slot.task], self.envs.make(slot.task)
        return True

    def _start(self, slot: _Slot) -> None:
        if (slot.env is None or not self.pending[slot.task]) and not self._open_env(slot):
            slot.active = False
            return
        slot.episode = self.pending[slot.task].popleft()
        obs = self.envs.reset(slot.env, slot.task, slot.episode)
        slot.steps = 0
        slot.history = deque([obs] * self.plan.history, maxlen=self.plan.history)
        key = self.plan.video_key
        record = key is not None and slot.episode < self.plan.videos
        slot.frames = [obs[key]] if record else None
        slot.active = True

    def _state(self, g: int, restarted: set[int], finished: int) -> GroupState:
        rows = [self.slots[i] for i in self.groups[g]]
        obs = {k: np.stack([[o[k] for o in s.history] for s in rows]) for k in self.plan.obs_keys}
        return GroupState(
            obs=obs,
            task_id=np.array([max(s.task_id, 0) for s in rows], dtype=np.int64),
            active=np.array([s.active for s in rows]),
            restarted=np.array([i in restarted for i in self.groups[g]]),
            finished=finished,
        )

    @property
    def num_groups(self) -> int:
        return len(self.groups)

    def start(self) -> list[GroupState]:
        started = time.perf_counter()
        for slot in self.slots:
            self._start(slot)
        self.env_s += time.perf_counter() - started
        return [self._state(g, set(self.groups[g]), 0) for g in range(self.num_groups)]

    def step(self, g: int, actions: np.ndarray) -> GroupState:
        """Step the live envs of group `g` with their rows of `actions` (S_g, A); episodes
        that end are recorded and their slots start the next episode waiting."""
        started = time.perf_counter()
        restarted, finished = set(), 0
        for row, i in enumerate(self.groups[g]):
            slot = self.slots[i]
            if not slot.active:
                continue
            obs, success, ended = self.envs.step(slot.env, actions[row])
            slot.steps += 1
            self.env_steps += 1
            slot.history.append(obs)
            if slot.frames is not None:
                slot.frames.append(obs[self.plan.video_key])
            if success or ended or slot.steps >= self.plan.max_steps:
                self.results[slot.task].append((success, slot.steps))
                self._write_video(slot, success)
                finished += 1
                self._start(slot)
                restarted.add(i)
        self.env_s += time.perf_counter() - started
        return self._state(g, restarted, finished)

    def _write_video(self, slot: _Slot, success: bool) -> None:
        p = self.plan
        if slot.frames is None or p.out_dir is None or p.write_video is None:
            return
        name = f"{slot.task}_ep{slot.episode}_{'success' if success else 'fail'}"
        frames = [f[:, ::-1] for f in slot.frames] if self.envs.upside_down else slot.frames
        p.write_video(Path(p.out_dir) / "videos" / f"{name}.mp4", frames)

    def close(self) -> tuple[dict[str, list[tuple[bool, int]]], int, float]:
        """Close every env; the episodes' (success, length) per task, env steps, env time."""
        for slot in self.slots:
            if slot.env is not None:
                self.envs.close(slot.env)
                slot.env = None
        return self.results, self.env_steps, self.env_s


class LocalRunner:
    """The runner in this process: `submit` steps at once, `result` hands the state over."""

    def __init__(self, envs: Envs, plan: Plan) -> None:
        self.runner = EpisodeRunner(envs, plan)
        self.num_groups = self.runner.num_groups
        self._done: dict[int, GroupState] = {}

    def start(self) -> list[GroupState]:
        return self.runner.start()

    def submit(self, g: int, actions: np.ndarray) -> None:
        self._done[g] = self.runner.step(g, actions)

    def result(self, g: int) -> GroupState:
        return self._done.pop(g)

    def close(self) -> tuple[dict[str, list[tuple[bool, int]]], int, float]:
        return self.runner.close()

    def terminate(self) -> None:
        """Nothing to stop: the envs live in this process."""


def _serve(connection: Any, envs: Envs, plan: Plan) -> None:
    """The worker: build the runner here (envs cannot be pickled), then answer calls."""
    die_with_parent()
    try:
        runner = EpisodeRunner(envs, plan)
        connection.send(("ok", runner.start()))
        while True:
            call, args = connection.recv()
            if call == "step":
                connection.send(("ok", runner.step(*args)))
            else:  # close
                connection.send(("ok", runner.close()))
                return
    except BaseException:  # the parent re-raises it with the worker's traceback
        connection.send(("error", traceback.format_exc()))


class WorkerRunner:
    """The runner in a worker process, so that env steps overlap the policy's calls: after
    `submit(g)` this process is free until `result(g)`. A worker that dies is an error
    naming it, not a hang."""

    def __init__(self, envs: Envs, plan: Plan, poll_s: float = 0.5) -> None:
        ctx = mp.get_context("fork")  # the worker inherits the imports and the env factory
        self._connection, theirs = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(theirs, envs, plan), daemon=True)
        self.process.start()
        theirs.close()
        self.poll_s = poll_s
        # The worker opens its envs now; `start` collects their first observations, so that
        # several workers open theirs at the same time.
        self.num_groups = group_count(plan)
        self._in_flight: list[int] = []

    def _receive(self) -> Any:
        while not self._connection.poll(self.poll_s):
            if not self.process.is_alive():
                raise self._died()
        try:
            status, value = self._connection.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if status == "error":
            raise RuntimeError(f"the evaluation worker failed:\n{value}")
        return value

    def _died(self) -> RuntimeError:
        self.process.join(1)
        return RuntimeError(
            f"the evaluation worker (pid {self.process.pid}) died "
            f"(exit code {self.process.exitcode})"
        )

    def start(self) -> list[GroupState]:
        return self._receive()

    def submit(self, g: int, actions: np.ndarray) -> None:
        try:
            self._connection.send(("step", (g, actions)))
        except OSError:
            raise self._died() from None
        self._in_flight.append(g)

    def result(self, g: int) -> GroupState:
        if self._in_flight[0] != g:  # answers come in the order of the calls
            raise RuntimeError(f"result({g}) asked while {self._in_flight[0]} comes first")
        self._in_flight.pop(0)
        return self._receive()

    def close(self) -> tuple[dict[str, list[tuple[bool, int]]], int, float]:
        self._connection.send(("close", ()))
        closed = self._receive()
        self.process.join(10)
        return closed

    def terminate(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)


def shard(plan: Plan, shares: int) -> list[Plan]:
    """`shares` plans, each with every `shares`-th task and its part of the envs and groups;
    fewer when there are fewer tasks."""
    n = min(shares, len(plan.tasks))
    return [
        replace(
            plan,
            tasks=list(plan.tasks[k::n]),
            max_envs=max(1, plan.max_envs // n),
            groups=max(1, plan.groups // n),
        )
        for k in range(n)
    ]


class ShardedRunner:
    """One worker per share of the tasks (`shard`); their groups numbered one after the
    other, so the caller sees one runner whose groups step on several cores."""

    def __init__(self, envs: Envs, plan: Plan, workers: int) -> None:
        self.workers: list[WorkerRunner] = []
        try:
            for share in shard(plan, workers):
                self.workers.append(WorkerRunner(envs, share))
        except BaseException:
            self.terminate()
            raise
        self._route = [(w, g) for w, r in enumerate(self.workers) for g in range(r.num_groups)]
        self.num_groups = len(self._route)

    def start(self) -> list[GroupState]:
        return [state for w in self.workers for state in w.start()]

    def submit(self, g: int, actions: np.ndarray) -> None:
        w, local = self._route[g]
        self.workers[w].submit(local, actions)

    def result(self, g: int) -> GroupState:
        w, local = self._route[g]
        return self.workers[w].result(local)

    def close(self) -> tuple[dict[str, list[tuple[bool, int]]], int, float]:
        results: dict[str, list[tuple[bool, int]]] = {}
        env_steps, env_s = 0, 0.0
        for worker in self.workers:
            r, steps, seconds = worker.close()
            results.update(r)
            env_steps, env_s = env_steps + steps, env_s + seconds
        return results, env_steps, env_s

    def terminate(self) -> None:
        for worker in self.workers:
            worker.terminate()


def make_runner(envs: Envs, plan: Plan, workers: int) -> LocalRunner | WorkerRunner | ShardedRunner:
    """Envs in this process (0 workers), in one worker, or in `workers` worker processes."""
    if workers == 0:
        return LocalRunner(envs, plan)
    if workers == 1:
        return WorkerRunner(envs, plan)
    return ShardedRunner(envs, plan, workers)
