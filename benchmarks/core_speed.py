"""Speed of the QueST core (paper preset by default), printed as JSON.

    python benchmarks/core_speed.py [--threads 2] [--steps 5] [--setting libero-images --batch 32]
        [--preset small] [--train-only]

- tokenizer_train_samples_per_s: stage-1 step (forward, backward, AdamW), B=256, A=4;
- prior_train_samples_per_s: stage-2 step, B=256, context = task embedding + one 39-d
  state observation (two context tokens), target tokens from the frozen tokenizer;
- finetune_train_samples_per_s: the few-shot step (prior NLL + 10 x decoder L1), B=256;
- chunk_latency_ms_b1 / _b50: prior sampling (top-k, KV cache) + decoding all T=32 actions;
- plan_latency_ms_b1 / _b50: the same, decoding only the T_a=8 executed actions, which is
  what select_action does; both for each inference precision (fp32, bf16, int8 weights).
Settings: `metaworld-state` (default: one 39-d state, 45 task ids, A=4) or `libero-images`
(the authors' LIBERO observations: two 128x128 cameras, joint_states, ee_pos,
gripper_states; a 512-d instruction embedding; A=7).
"""

from __future__ import annotations

import argparse
import json
import platform

import torch
from timing import timed

from skillquest.policies.base import INFERENCE_PRECISIONS
from skillquest.policies.quest import QuestPolicy, quest_config

# setting -> (action dim, observation shapes, task input)
SETTINGS: dict[str, tuple[int, dict[str, tuple[int, ...]], dict[str, int]]] = {
    "metaworld-state": (4, {"obs_gt": (39,)}, {"num_tasks": 45}),
    "libero-images": (
        7,
        {
            "agentview_rgb": (3, 128, 128),
            "eye_in_hand_rgb": (3, 128, 128),
            "joint_states": (7,),
            "ee_pos": (3,),
            "gripper_states": (2,),
        },
        {"task_emb_dim": 512},
    ),
}


def make_batch(b: int, setting: str = "metaworld-state") -> dict:
    action_dim, shapes, task = SETTINGS[setting]
    obs = {
        k: torch.randint(0, 256, (b, 1, *s), dtype=torch.uint8)
        if len(s) == 3
        else torch.randn(b, 1, *s)
        for k, s in shapes.items()
    }
    batch = {"obs": obs, "actions": torch.rand(b, 32, action_dim) * 2 - 1}
    if "num_tasks" in task:
        batch["task_id"] = torch.randint(0, task["num_tasks"], (b,))
    else:
        batch["task_emb"] = torch.randn(b, task["task_emb_dim"])
    return batch


def train_step_seconds(
    policy: QuestPolicy,
    stage: str,
    b: int,
    steps: int,
    setting: str = "metaworld-state",
    precision: str = "fp32",
    cached_targets: bool = False,
) -> float:
    """One optimizer step; `precision` bf16 is the trainer's autocast; `cached_targets`
    hands the prior its target tokens as the trainer does (computed once per dataset)."""
    policy.set_stage(stage)  # type: ignore[arg-type]
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-4)
    batch = make_batch(b, setting)
    if cached_targets:
        batch["target_tokens"] = policy.target_tokens(batch["actions"])
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")

    def step() -> None:
        with autocast:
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
    parser.add_argument("--setting", default="metaworld-state", choices=sorted(SETTINGS))
    parser.add_argument("--batch", type=int, default=256, help="training batch size")
    parser.add_argument("--preset", default="paper", choices=["paper", "small"])
    parser.add_argument("--train-only", action="store_true", help="skip the inference timings")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    action_dim, shapes, task = SETTINGS[args.setting]
    policy = QuestPolicy(quest_config(args.preset, action_dim, shapes, **task))
    b = args.batch
    result: dict[str, object] = {
        "preset": args.preset,
        "setting": args.setting,
        "batch": b,
        "threads": args.threads,
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "tokenizer_params_m": round(sum(p.numel() for p in policy.tokenizer.parameters()) / 1e6, 3),
        "prior_params_m": round(sum(p.numel() for p in policy.prior.parameters()) / 1e6, 3),
    }
    # Training, fp32 and the trainer's bf16 autocast side by side, measured back to back.
    modes = {"fp32": {}, "bf16": {"precision": "bf16"}}
    modes_prior = {**modes, "bf16 + cached targets": {"precision": "bf16", "cached_targets": True}}
    for stage, stage_modes in (("tokenizer", modes), ("prior", modes_prior), ("finetune", modes)):
        result[f"{stage}_train_samples_per_s"] = {
            name: round(
                b / train_step_seconds(policy, stage, b, args.steps, args.setting, **kwargs), 1
            )
            for name, kwargs in stage_modes.items()
        }
    if args.train_only:
        print(json.dumps(result, indent=2))
        return
    # Inference: fp32 and the faster precisions (Policy.for_inference), side by side.
    policy.eval()
    models = {p: policy.for_inference(p) for p in INFERENCE_PRECISIONS}
    for size in (1, 50):
        batch = make_batch(size, args.setting)
        for name, model in models.items():
            with torch.inference_mode():
                chunk = timed(lambda b=batch, m=model: m.predict_action_chunk(b), args.repeats)
                plan = timed(lambda b=batch, m=model: m.plan_actions(b), args.repeats)
            result.setdefault(f"chunk_latency_ms_b{size}", {})[name] = round(chunk * 1e3, 2)  # type: ignore[union-attr]
            result.setdefault(f"plan_latency_ms_b{size}", {})[name] = round(plan * 1e3, 2)  # type: ignore[union-attr]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
