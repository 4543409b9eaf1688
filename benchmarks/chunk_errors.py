"""Where a trained policy's action chunks go wrong, offline, per task (issue 15's ladder).

    python benchmarks/chunk_errors.py --data DIR --tasks a,b --run runs/x [--run runs/y] \
        [--windows 512] [--first 8]

On the windows of the demonstrations in DIR (collect them with another --seed than the
training demos to hold them out), for every run:
- `chunk_l1`: L1 between `predict_action_chunk` and the demo's next actions (the first
  `--first` of them, padded steps excluded); for QueST also with greedy decoding;
- QueST only: `reconstruction_l1` (encode the demo's actions, decode them: the tokenizer's
  own error), the prior's `nll` and `token_accuracy` against the demo's tokens.
The L1 floor is the demos' own noise (0.2 Gaussian, clipped): about 0.16. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from skillquest.data.dataset import DemoDataset
from skillquest.envs import metaworld as mw
from skillquest.pipeline import task_ids
from skillquest.policies import load_policy
from skillquest.policies.quest import QuestPolicy


def masked_l1(predicted: torch.Tensor, batch: dict, first: int) -> float:
    keep = ~batch["action_is_pad"][:, :first]
    error = (predicted[:, :first] - batch["actions"][:, :first]).abs().mean(-1)
    return float(error[keep].mean())


@torch.no_grad()
def errors(policy, dataset: DemoDataset, task_id: int, windows: int, first: int) -> dict:
    rows = (dataset.task_id == task_id).nonzero().squeeze(1)
    rows = rows[torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))][:windows]
    batch = dataset.batch(rows)
    torch.manual_seed(0)
    out = {
        "windows": len(rows),
        "chunk_l1": masked_l1(policy.predict_action_chunk(batch), batch, first),
    }
    if isinstance(policy, QuestPolicy):
        tokens = policy.target_tokens(batch["actions"])
        out["reconstruction_l1"] = masked_l1(policy.tokenizer.decode(tokens), batch, first)
        policy.config = replace(policy.config, greedy=True)
        out["chunk_l1_greedy"] = masked_l1(policy.predict_action_chunk(batch), batch, first)
        policy.config = replace(policy.config, greedy=False)
        obs_emb = policy.encode_obs(batch)
        logits = policy.prior(policy.context(obs_emb, batch), tokens)
        out["nll"] = float(policy.prior.nll(logits, tokens))
        out["token_accuracy"] = float((logits.argmax(-1) == tokens).float().mean())
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", required=True)
    parser.add_argument("--tasks", required=True)
    parser.add_argument("--run", action="append", required=True)
    parser.add_argument("--windows", type=int, default=512, help="per task")
    parser.add_argument("--first", type=int, default=8, help="actions of each chunk compared")
    args = parser.parse_args()
    tasks = mw.task_set(args.tasks)
    files = [Path(args.data) / f"{t}.hdf5" for t in tasks]
    report = {}
    for run in args.run:
        policy = load_policy(Path(run) / "policy").eval()
        dataset = DemoDataset(
            files,
            tuple(policy.config.obs_shapes),
            task_ids(),
            policy.sequence_length,
            policy.config.obs_history,
        )
        per_task = {
            t: errors(policy, dataset, task_ids()[t], args.windows, args.first) for t in tasks
        }
        keys = [k for k in next(iter(per_task.values())) if k != "windows"]
        mean = {k: round(sum(r[k] for r in per_task.values()) / len(per_task), 4) for k in keys}
        report[run] = {"mean": mean, "per_task": per_task}
    print(json.dumps({"first_actions": args.first, "data": args.data, "runs": report}, indent=2))


if __name__ == "__main__":
    main()
