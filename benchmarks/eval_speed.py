"""Evaluation throughput: the sequential path against env stepping in worker processes (one
overlapping the policy, or two each stepping half the tasks on its own core), back to back
in one run, on the same policy, tasks and episodes. Prints JSON.

    python benchmarks/eval_speed.py [--run runs/demo] [--tasks a,b,...] [--episodes 10]

Without --run an untrained `small` QueST policy acts (every episode then lasts max-steps,
which is what the throughput of stepping is measured on). 50 envs at once by default.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from skillquest.envs import metaworld as mw
from skillquest.evaluate import EvalConfig, evaluate_metaworld
from skillquest.pipeline import task_ids
from skillquest.policies import load_policy, make_policy

MODES = {
    "sequential (1 group, no worker)": {"env_groups": 1, "env_workers": 0},
    "2 groups, no worker": {"env_groups": 2, "env_workers": 0},
    "2 groups, env worker": {"env_groups": 2, "env_workers": 1},
    "2 env workers, half the tasks each": {"env_groups": 2, "env_workers": 2},
    "2 env workers, 2 groups each": {"env_groups": 4, "env_workers": 2},
}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", help="a trained MetaWorld run (default: an untrained policy)")
    default = "button-press-topdown,door-open,drawer-close,reach,window-open"
    parser.add_argument("--tasks", default=default)
    parser.add_argument("--episodes", type=int, default=10, help="per task")
    parser.add_argument("--envs-per-task", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    tasks = tuple(mw.task_set(args.tasks))
    if args.run:
        policy = load_policy(f"{args.run}/policy")
    else:
        torch.manual_seed(0)
        policy = make_policy("quest", "small", 4, {"obs_gt": (39,)}, num_tasks=len(task_ids()))
    results: dict[str, list[dict]] = {m: [] for m in MODES}
    for _ in range(args.repeats):  # interleaved, so that a slow spell hits every mode
        for mode, settings in MODES.items():
            config = EvalConfig(
                episodes=args.episodes,
                seed=1,
                max_steps=args.max_steps,
                envs_per_task=args.envs_per_task,
                **settings,
            )
            start = time.perf_counter()
            info = evaluate_metaworld(policy, tasks, task_ids(), config)
            overall = info["overall"]
            results[mode].append(
                {
                    "wall_s": round(time.perf_counter() - start, 2),
                    "env_steps_per_s": overall["env_steps_per_s"],
                    "env_steps": overall["env_steps"],
                    "policy_s": overall["policy_s"],
                    "env_s": overall["env_s"],
                    "mean_task_pc_success": overall["mean_task_pc_success"],
                }
            )
    base = max(r["env_steps_per_s"] for r in results["sequential (1 group, no worker)"])
    summary = {
        "machine": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "policy": args.run or "untrained small QueST",
        "tasks": tasks,
        "envs_at_once": min(50, len(tasks) * args.envs_per_task),
        "modes": results,
        "best_ratio_to_sequential": {
            m: round(max(r["env_steps_per_s"] for r in rs) / base, 2) for m, rs in results.items()
        },
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
