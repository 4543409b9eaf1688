"""Speed of the QueST core with the paper preset, printed as JSON.

    python benchmarks/core_speed.py [--threads 2] [--steps 5]

- tokenizer_train_samples_per_s: stage-1 step (forward, backward, AdamW), B=256, A=4;
- prior_train_samples_per_s: stage-2 step, B=256, context = task embedding + one 39-d
  state observation (two context tokens), target tokens from the frozen tokenizer;
- finetune_train_samples_per_s: the few-shot step (prior NLL + 10 x decoder L1), B=256;
- chunk_latency_ms_b1 / _b50: prior sampling (top-k, KV cache) + decoding all T=32 actions;
- plan_latency_ms_b1 / _b50: the same, decoding only the T_a=8 executed actions, which is
  what select_action does.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable

import torch

from skillquest.policies.quest import QuestPolicy, quest_config


def timed(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median seconds per call."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def make_batch(b: int, num_tasks: int = 45) -> dict:
    return {
        "obs": {"obs_gt": torch.randn(b, 1, 39)},
        "actions": torch.rand(b, 32, 4) * 2 - 1,
        "task_id": torch.randint(0, num_tasks, (b,)),
    }


def train_step_seconds(policy: QuestPolicy, stage: str, b: int, steps: int) -> float:
    policy.set_stage(stage)  # type: ignore[arg-type]
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-4)
    batch = make_batch(b)

    def step() -> None:
        loss, _ = policy(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return timed(step, steps, warmup=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed train steps per stage")
    parser.add_argument("--repeats", type=int, default=20, help="timed chunks per batch size")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45))
    b = 256
    result: dict[str, object] = {
        "preset": "paper",
        "threads": args.threads,
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "tokenizer_params_m": round(sum(p.numel() for p in policy.tokenizer.parameters()) / 1e6, 3),
        "prior_params_m": round(sum(p.numel() for p in policy.prior.parameters()) / 1e6, 3),
    }
    result["tokenizer_train_samples_per_s"] = round(
        b / train_step_seconds(policy, "tokenizer", b, args.steps), 1
    )
    for stage in ("prior", "finetune"):
        result[f"{stage}_train_samples_per_s"] = round(
            b / train_step_seconds(policy, stage, b, args.steps), 1
        )
    policy.eval()
    for size in (1, 50):
        batch = make_batch(size)
        with torch.inference_mode():
            chunk = timed(lambda batch=batch: policy.predict_action_chunk(batch), args.repeats)
            plan = timed(lambda batch=batch: policy.plan_actions(batch), args.repeats)
        result[f"chunk_latency_ms_b{size}"] = round(chunk * 1e3, 2)
        result[f"plan_latency_ms_b{size}"] = round(plan * 1e3, 2)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
