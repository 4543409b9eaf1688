"""What bounds QueST's chunk latency at batch 1 on a CPU, printed as JSON.

    python benchmarks/batch1_floor.py [--threads 2] [--repeats 20]

Paper preset, MetaWorld state. Times, for 8 skill tokens: the prior's sampling as it runs
(eager, key/value cache); the prior's linear layers alone, 8 times over (fp32 and bf16
weights: the weight-streaming floor that no rewrite of the rest removes); and a static-shape
variant of the cached step (one position per call, full-size cache with a mask, the same
shapes every call) eager and under torch.compile — the attempt to remove PyTorch's per-op
cost. Tokens of the static variant are checked equal to the prior's (greedy).
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn.functional as F
from core_speed import make_batch
from timing import timed

from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.policies.quest.prior import SkillPrior


def static_step(prior: SkillPrior):
    """One position through the prior's blocks, writing its keys/values at `pos`."""
    blocks = prior.transformer.blocks

    def step(x, pos, keys, values):
        for i, block in enumerate(blocks):
            attn = block.self_attn
            b, _, d = x.shape
            qkv = attn.qkv(block.norm_self(x)).view(b, 1, 3, attn.heads, d // attn.heads)
            q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
            keys[i].index_copy_(2, pos.view(1), k)
            values[i].index_copy_(2, pos.view(1), v)
            mask = (torch.arange(keys.shape[3]) <= pos)[None, None, None, :]
            y = F.scaled_dot_product_attention(q, keys[i], values[i], mask)
            x = x + attn.out(y.transpose(1, 2).reshape(b, 1, d))
            x = x + block.ff(block.norm_ff(x))
        return prior.head(prior.transformer.norm(x[:, -1]))

    return step


@torch.no_grad()
def static_sample(prior: SkillPrior, context: torch.Tensor, step) -> torch.Tensor:
    b, c, d = context.shape
    heads = prior.transformer.blocks[0].self_attn.heads
    keys = context.new_zeros(
        len(prior.transformer.blocks), b, heads, c + prior.num_tokens, d // heads
    )
    values = torch.zeros_like(keys)
    for j in range(c):
        step(context[:, j : j + 1], torch.tensor(j), keys, values)
    x, tokens = prior._embed(prior._start(b, context.device), 0), []
    for i in range(prior.num_tokens):
        tokens.append(step(x, torch.tensor(c + i), keys, values).argmax(-1))
        x = prior._embed(tokens[-1][:, None], i + 1)
    return torch.stack(tokens, 1)


@torch.no_grad()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45)).eval()
    prior, batch = policy.prior, make_batch(1)
    context = policy.context(policy.encode_obs(batch), batch)
    linears = [m for m in prior.modules() if isinstance(m, torch.nn.Linear)]

    def gemv(dtype: torch.dtype):
        weights = [(m.weight.to(dtype), m.bias.to(dtype)) for m in linears]
        inputs = [torch.randn(1, m.in_features, dtype=dtype) for m in linears]
        return lambda: [
            F.linear(x, *w) for _ in range(8) for x, w in zip(inputs, weights, strict=True)
        ]

    step = static_step(prior)
    compiled = torch.compile(step, dynamic=False)
    began = time.perf_counter()
    compiled_tokens = static_sample(prior, context, compiled)
    compile_s = time.perf_counter() - began
    reference, _ = prior.sample(context, greedy=True)
    ms = {
        "prior_sample_eager_cache": timed(lambda: prior.sample(context), args.repeats),
        "chunk_eager_fp32": timed(lambda: policy.predict_action_chunk(batch), args.repeats),
        "linears_only_fp32": timed(gemv(torch.float32), args.repeats),
        "linears_only_bf16": timed(gemv(torch.bfloat16), args.repeats),
        "static_step_eager": timed(lambda: static_sample(prior, context, step), args.repeats),
        "static_step_compiled": timed(
            lambda: static_sample(prior, context, compiled), args.repeats
        ),
    }
    print(json.dumps({
        "threads": args.threads,
        "torch": torch.__version__,
        "prior_linear_weights_mb": round(sum(m.weight.numel() for m in linears) * 4 / 1e6, 1),
        "ms": {k: round(v * 1e3, 2) for k, v in ms.items()},
        "compile_s": round(compile_s, 1),
        "static_tokens_equal": bool(torch.equal(reference, compiled_tokens))
        and bool(torch.equal(reference, static_sample(prior, context, step))),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
