"""Training-step speed of our QueST against the authors' modules, in one run, as JSON.

    python benchmarks/training_vs_authors.py --authors-python DIR/.venv/bin/python \
        --authors-src DIR [--threads 2] [--rounds 2] [--batch 256]

Paper preset, MetaWorld state, batch 256, the same thread count. Ours: the trainer's step
(benchmarks/core_speed.py's `train_step_seconds`) in fp32 and as `--mixed-precision auto`
runs it on this CPU (bf16 autocast; the prior with its targets cached once per dataset);
theirs: benchmarks/authors_training.py in their own environment. Alternated for `--rounds`
rounds so that drift of a shared machine shows up in both.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import torch
from core_speed import train_step_seconds

from skillquest.policies.quest import QuestPolicy, quest_config

OURS = {
    "tokenizer": {"fp32": {}, "auto (bf16)": {"precision": "bf16"}},
    "prior": {
        "fp32": {},
        "auto (bf16, cached targets)": {"precision": "bf16", "cached_targets": True},
    },
}


def ours(threads: int, steps: int, b: int) -> dict[str, dict[str, float]]:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    policy = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45))
    return {
        stage: {
            mode: round(b / train_step_seconds(policy, stage, b, steps, **kwargs), 1)
            for mode, kwargs in modes.items()
        }
        for stage, modes in OURS.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-python", required=True)
    parser.add_argument("--authors-src", required=True)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    script = Path(__file__).with_name("authors_training.py")
    rounds = []
    for _ in range(args.rounds):
        command = [args.authors_python, "-W", "ignore", str(script), "--authors-src",
                   args.authors_src, "--threads", str(args.threads), "--steps", str(args.steps),
                   "--batch", str(args.batch)]  # fmt: skip
        theirs = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        rounds.append(
            {"authors": json.loads(theirs), "ours": ours(args.threads, args.steps, args.batch)}
        )
    ratios = {
        f"{stage} {mode}": [
            round(r["ours"][stage][mode] / r["authors"][f"{stage}_train_samples_per_s"], 2)
            for r in rounds
        ]
        for stage, modes in OURS.items()
        for mode in modes
    }
    print(json.dumps({"threads": args.threads, "batch": args.batch, "torch": torch.__version__,
                      "rounds": rounds, "speedup_over_authors": ratios}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
