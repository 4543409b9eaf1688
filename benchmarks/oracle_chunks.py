"""Issue 15: how much task success the skill tokenizer itself allows, measured online.

At every replanning step the scripted expert is rolled forward T=32 steps in a copy of the
env (noise-free, closed loop inside the copy); the real env then executes the first T_a
actions of that chunk — as they are (`expert chunks`: the cost of open-loop chunks), or
after the tokenizer's round trip, decode(encode(chunk)) (`tokenizer chunks`: the cost of
the skill tokens). QueST's prior can do no better than the second. Prints JSON.

    python benchmarks/oracle_chunks.py --run runs/ladder/prior-nodropout --tasks a,b \
        [--episodes 20] [--seed 12345] [--execution-horizon 8]
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np
import torch

from skillquest.data.collect import episode_seed
from skillquest.envs import metaworld as mw
from skillquest.policies import load_policy

# What the env's next steps depend on (copy.deepcopy of a MetaWorld env does not simulate
# like the original: its copy diverges within a step).
FIELDS = ("qpos", "qvel", "mocap_pos", "mocap_quat", "act", "ctrl", "qacc_warmstart")


def expert_chunk(env, state: np.ndarray, expert, length: int) -> np.ndarray:
    """The expert's next `length` actions, found by running it in `env` and rewinding."""
    saved = {f: np.copy(getattr(env.data, f)) for f in FIELDS}
    saved_time, prev_obs, steps = env.data.time, env._prev_obs.copy(), env.curr_path_length
    env.curr_path_length = 0  # the look-ahead may pass the episode's step limit
    actions = []
    for _ in range(length):
        action = np.clip(expert.get_action(state), -1, 1)
        actions.append(action)
        state, *_ = env.step(action)
    for f, value in saved.items():
        getattr(env.data, f)[...] = value
    env.data.time, env._prev_obs, env.curr_path_length = saved_time, prev_obs, steps
    mujoco.mj_forward(env.model, env.data)
    return np.asarray(actions, dtype=np.float32)


def episode(env, task: str, seed: int, tokenizer, horizon: int, length: int) -> bool:
    expert = mw.expert(task)
    state = mw.reset(env, seed)
    steps = 0
    while True:
        chunk = expert_chunk(env, state, expert, length)
        if tokenizer is not None:
            with torch.no_grad():
                tokens = tokenizer.encode(torch.from_numpy(chunk)[None])
                chunk = tokenizer.decode(tokens)[0].float().numpy()
        for action in chunk[:horizon]:
            state, _, _, _, info = env.step(action)
            steps += 1
            if info["success"]:
                return True
            if steps == mw.MAX_EPISODE_STEPS:
                return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a QueST run (its tokenizer)")
    parser.add_argument("--tasks", required=True)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--execution-horizon", type=int, default=8)
    args = parser.parse_args()
    tokenizer = load_policy(f"{args.run}/policy").tokenizer.eval()
    length = tokenizer.config.sequence_length
    result: dict[str, dict[str, float]] = {}
    for task in mw.task_set(args.tasks):
        env = mw.make_env(task, args.seed)
        for name, tok in (("expert chunks", None), ("tokenizer chunks", tokenizer)):
            wins = [
                episode(env, task, episode_seed(args.seed, e), tok, args.execution_horizon, length)
                for e in range(args.episodes)
            ]
            result.setdefault(task, {})[name] = 100.0 * float(np.mean(wins))
        print(task, result[task], flush=True)
    means = {
        k: round(float(np.mean([r[k] for r in result.values()])), 1)
        for k in next(iter(result.values()))
    }
    print(json.dumps({"run": args.run, "episodes": args.episodes, "seed": args.seed,
                      "execution_horizon": args.execution_horizon, "per_task": result,
                      "mean": means}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
