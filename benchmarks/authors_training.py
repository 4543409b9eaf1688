"""Training-step speed of the authors' QueST modules (pairlab/QueST), printed as JSON.

Runs in the authors' own environment (see benchmarks/authors_inference.py; nothing of
theirs is copied here). `benchmarks/training_vs_authors.py` runs this beside ours.

    <authors venv>/bin/python benchmarks/authors_training.py --authors-src DIR [--threads 2]

Their two steps as their `QueST.compute_loss` runs them, paper hyperparameters, MetaWorld
state (A=4, context = task embedding + one projected 39-d state), fp32 as their trainer:
- tokenizer (stage 0): SkillVAE forward, L1, backward, AdamW step;
- prior (stage 1): tokens from the autoencoder (no grad), SkillGPT teacher forcing, cross
  entropy, then — as their code does in every prior step — multinomial sampling of tokens
  and decoding them to actions for an L1 term scaled by 0 (its graph still goes backward
  through the decoder), AdamW step on the prior, task embedding and projection.
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from authors_modules import authors_modules
from timing import timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-src", required=True, help="checkout of pairlab/QueST")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch", type=int, default=256)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vae, gpt, task_emb, obs_proj = authors_modules(args.authors_src)
    b = args.batch
    actions = torch.rand(b, 32, 4) * 2 - 1
    task_id, state = torch.randint(0, 45, (b,)), torch.randn(b, 39)
    vae_opt = torch.optim.AdamW(vae.parameters(), lr=1e-4, weight_decay=1e-4)
    prior_params = [*gpt.parameters(), *task_emb.parameters(), *obs_proj.parameters()]
    prior_opt = torch.optim.AdamW(prior_params, lr=1e-4, weight_decay=1e-4)
    codebook_size = 1000

    def tokenizer_step() -> None:
        pred = vae(actions)[0]
        loss = F.l1_loss(pred, actions)
        vae_opt.zero_grad(set_to_none=True)
        loss.backward()
        vae_opt.step()

    def prior_step() -> None:
        with torch.no_grad():
            indices = vae.get_indices(actions).long()
        context = torch.cat([task_emb(task_id)[:, None], obs_proj(state)[:, None]], 1)
        start = torch.full((b, 1), 1000, dtype=torch.long)
        logits = gpt(torch.cat([start, indices[:, :-1]], 1), context)
        nll = F.cross_entropy(logits.reshape(-1, logits.size(-1)), indices.reshape(-1))
        with torch.no_grad():
            probs = torch.softmax(logits[:, :, :codebook_size], -1)
            sampled = torch.multinomial(probs.view(-1, codebook_size), 1).view(b, -1)
        l1 = F.l1_loss(vae.decode_actions(sampled), actions)
        loss = nll + 0.0 * l1
        prior_opt.zero_grad(set_to_none=True)
        loss.backward()
        prior_opt.step()

    vae.train(), gpt.train()
    result = {"implementation": "authors", "threads": args.threads, "batch": b}
    for name, step in (("tokenizer", tokenizer_step), ("prior", prior_step)):
        result[f"{name}_train_samples_per_s"] = round(b / timed(step, args.steps, warmup=1), 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
