"""Chunk latency of our QueST against the authors' modules, in one run, printed as JSON.

    python benchmarks/inference_vs_authors.py --authors-python DIR/.venv/bin/python \
        --authors-src DIR [--threads 2] [--rounds 2]

Ours through the public calls a user makes (`predict_action_chunk`: sample 8 skill tokens +
decode 32 actions; `select_action` on a fresh queue: the same, decoding the 8 executed
actions), for fp32 eager and each faster inference mode; theirs through
benchmarks/authors_inference.py in their own environment (their modules, their pins). Both
with the paper preset, MetaWorld state observations, the same thread count, alternated for
`--rounds` rounds so that drift of a shared machine shows up in both.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
from pathlib import Path

import torch
from core_speed import make_batch
from timing import timed

from skillquest.policies.base import INFERENCE_PRECISIONS
from skillquest.policies.quest import QuestPolicy, quest_config


def ours(threads: int, repeats: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    result = {}
    exact = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45)).eval()
    for mode in INFERENCE_PRECISIONS:
        policy = exact.for_inference(mode)
        for b in (1, 50):
            batch = make_batch(b)

            def plan(batch=batch, policy=policy) -> None:
                policy.reset()
                policy.select_action(batch)

            chunk = timed(
                lambda batch=batch, policy=policy: policy.predict_action_chunk(batch), repeats
            )
            result[f"{mode} chunk_latency_ms_b{b}"] = round(chunk * 1e3, 2)
            result[f"{mode} select_action_ms_b{b}"] = round(timed(plan, repeats) * 1e3, 2)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-python", required=True)
    parser.add_argument("--authors-src", required=True)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    script = Path(__file__).with_name("authors_inference.py")
    rounds = []
    for _ in range(args.rounds):
        theirs = subprocess.run(
            [args.authors_python, "-W", "ignore", str(script), "--authors-src", args.authors_src,
             "--threads", str(args.threads), "--repeats", str(args.repeats)],
            check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
        rounds.append({"authors": json.loads(theirs), "ours": ours(args.threads, args.repeats)})
    ratios = {}
    for key in rounds[0]["ours"]:
        size = key.rsplit("_", 1)[-1]
        ratios[key] = [
            round(r["authors"][f"chunk_latency_ms_{size}"] / r["ours"][key], 2) for r in rounds
        ]
    print(
        json.dumps(
            {
                "threads": args.threads,
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
                "rounds": rounds,
                "speedup_over_authors": ratios,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
