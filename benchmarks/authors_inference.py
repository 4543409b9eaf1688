"""Chunk latency of the authors' QueST modules (pairlab/QueST), printed as JSON.

Runs in the authors' own environment, never in ours: a checkout of their repository and a
venv with their pins (torch, vector-quantize-pytorch==1.14.24, positional-encodings==6.0.3,
einops==0.8.0). Nothing of theirs is copied here; their modules are imported from the
checkout given by --authors-src. `benchmarks/inference_vs_authors.py` runs this beside ours.

    <authors venv>/bin/python benchmarks/authors_inference.py --authors-src DIR [--threads 2]

One chunk is what their `QueST.sample_actions` does for MetaWorld state observations: the
context (task embedding + one projected 39-d state), `SkillGPT.get_indices_top_k` (8 tokens,
top-k 5, no key/value cache) and `SkillVAE.decode_actions` (32 actions), with the paper's
hyperparameters (their config/algo/quest.yaml).
"""

from __future__ import annotations

import argparse
import json

import torch
from authors_modules import authors_modules
from timing import timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-src", required=True, help="checkout of pairlab/QueST")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--batches", default="1,50")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vae, gpt, task_emb, obs_proj = authors_modules(args.authors_src)
    for m in (vae, gpt, task_emb, obs_proj):
        m.eval()

    def chunk(task_id: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        context = torch.cat([task_emb(task_id)[:, None], obs_proj(state)[:, None]], 1)
        indices = gpt.get_indices_top_k(context, 1000)
        return vae.decode_actions(indices)

    result: dict[str, object] = {"implementation": "authors", "threads": args.threads}
    for b in (int(s) for s in args.batches.split(",")):
        task_id, state = torch.randint(0, 45, (b,)), torch.randn(b, 39)
        with torch.inference_mode():
            assert chunk(task_id, state).shape == (b, 32, 4)
            seconds = timed(lambda t=task_id, s=state: chunk(t, s), args.repeats)
        result[f"chunk_latency_ms_b{b}"] = round(seconds * 1e3, 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
