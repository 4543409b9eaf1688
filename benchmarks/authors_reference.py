"""Issue 15, rung 5: the authors' SkillVAE / SkillGPT trained and rolled out by our pipeline.

Runs in the authors' environment (benchmarks/authors_inference.py says how to make it) with
this package installed beside their pins (`pip install --no-deps -e .` plus our other
dependencies, vector-quantize-pytorch staying at their 1.14.24). Their modules are imported
from the checkout given by --authors-src, never copied here. Everything else is ours and the
same as for our QueST: the demo windows, observation and task encoders, the trainer and its
recipe, the evaluator, the layouts.

    python benchmarks/authors_reference.py --authors-src DIR --data data/metaworld-hard \
        --tasks bin-picking,... --out runs/ladder/authors-modules

Sizes follow our `small` preset (tokenizer width 128, 2 + 2 layers; prior width 192, 4
layers, 4 heads, no prior dropout), so that the two implementations differ only in their
modules. Their FSQ runs in fp32 under autocast, as ours does (vector-quantize-pytorch only
turns off CUDA autocast). Resumable: finished stages and the evaluation are skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest import pipeline
from skillquest.envs import metaworld as mw
from skillquest.evaluate import EvalConfig
from skillquest.pipeline import RunConfig, load_dataset, task_ids
from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.train import TrainConfig, Trainer

CODEBOOK = 1000  # FSQ [8, 5, 5, 5]


class FP32Quantizer(nn.Module):
    """Their FSQ with autocast off: its projection and rounding in fp32."""

    def __init__(self, fsq: nn.Module) -> None:
        super().__init__()
        self.fsq = fsq
        self.codebook_size = fsq.codebook_size

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        with torch.autocast(z.device.type, enabled=False):
            return self.fsq(z.float())

    def indices_to_codes(self, indices: Tensor) -> Tensor:
        return self.fsq.indices_to_codes(indices)


class AuthorsTokenizer(nn.Module):
    """SkillVAE behind the calls QuestPolicy makes of its tokenizer."""

    def __init__(self, vae: nn.Module) -> None:
        super().__init__()
        self.vae = vae
        vae.vq = FP32Quantizer(vae.vq)
        self.codebook_size = CODEBOOK
        self.num_tokens = vae.skill_block_size // 4

    def forward(self, actions: Tensor, obs_emb: Tensor | None = None) -> SimpleNamespace:
        reconstruction, usage, _, _, _ = self.vae(actions)
        loss = F.l1_loss(reconstruction, actions)  # their stage-0 loss
        metrics = {"loss": loss.item(), "recon_l1": loss.item(), "codebook_usage": usage.item()}
        return SimpleNamespace(loss=loss, metrics=metrics)

    def encode(self, actions: Tensor) -> Tensor:
        return self.vae.get_indices(actions).long()

    def decode(self, tokens: Tensor, obs_emb: Tensor | None = None, steps: int | None = None):
        actions = self.vae.decode_actions(tokens)
        return actions if steps is None else actions[:, :steps]


class AuthorsPrior(nn.Module):
    """SkillGPT behind the calls QuestPolicy makes of its prior."""

    def __init__(self, gpt: nn.Module) -> None:
        super().__init__()
        self.gpt = gpt

    def forward(self, context: Tensor, tokens: Tensor) -> Tensor:
        start = torch.full_like(tokens[:, :1], self.gpt.start_token)
        return self.gpt(torch.cat([start, tokens[:, :-1]], 1), context)

    def sample(self, context, top_k, temperature, greedy, generator=None, use_cache=True):
        # Their sampler: top-k at a temperature, no greedy mode, no cache.
        self.gpt.beam_size, self.gpt.temperature = top_k, temperature
        tokens = self.gpt.get_indices_top_k(context, CODEBOOK)
        return tokens, tokens.new_zeros(0)

    def nll(self, logits: Tensor, tokens: Tensor) -> Tensor:
        return F.cross_entropy(logits.flatten(0, 1), tokens.flatten())


def authors_policy(authors_src: str, shapes: dict, num_tasks: int) -> QuestPolicy:
    sys.path.insert(0, authors_src)
    from quest.algos.quest_modules.skill_gpt import SkillGPT
    from quest.algos.quest_modules.skill_vae import SkillVAE

    policy = QuestPolicy(quest_config("small", mw.ACTION_DIM, shapes, num_tasks=num_tasks))
    c = policy.config
    t = c.tokenizer
    policy.tokenizer = AuthorsTokenizer(
        SkillVAE(
            action_dim=t.action_dim, encoder_dim=t.encoder_dim, decoder_dim=t.decoder_dim,
            skill_block_size=t.sequence_length, downsample_factor=t.downsample_factor,
            attn_pdrop=t.attn_dropout, use_causal_encoder=True, use_causal_decoder=True,
            encoder_heads=t.encoder_heads, encoder_layers=t.encoder_layers,
            decoder_heads=t.decoder_heads, decoder_layers=t.decoder_layers, vq_type="fsq",
            fsq_level=None, codebook_dim=512, codebook_size=1024,
        )
    )  # fmt: skip
    policy.prior = AuthorsPrior(
        SkillGPT(
            action_dim=t.action_dim, start_token=CODEBOOK, vocab_size=CODEBOOK, block_size=8,
            n_layer=c.prior_layers, n_head=c.prior_heads, n_embd=c.prior_dim,
            attn_pdrop=c.attn_dropout, embd_pdrop=c.embed_dropout, beam_size=c.top_k,
            temperature=c.temperature, device="cpu",
        )
    )  # fmt: skip
    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors-src", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--tasks", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", default="tokenizer=1000,prior=2000")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=12345)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recipe = dict(batch_size=128, lr=1e-3, warmup_steps=100, grad_clip=1.0, checkpoint_every=500)
    steps = dict(s.split("=") for s in args.steps.split(","))
    run = RunConfig(
        data_dir=args.data,
        tasks=tuple(mw.task_set(args.tasks)),
        stages={k: TrainConfig(steps=int(v), **recipe) for k, v in steps.items()},
    )
    (out / "reference.json").write_text(
        json.dumps({"authors_src": args.authors_src, "run": asdict(run)}, indent=2)
    )
    torch.manual_seed(0)
    shapes = {k: mw.obs_shape(k) for k in run.obs_keys}
    policy = authors_policy(args.authors_src, shapes, len(task_ids()))
    dataset = load_dataset(run, policy, None)
    policy.set_obs_stats(dataset.obs_stats())
    for stage in policy.training_stages:
        policy.set_stage(stage)
        Trainer(policy, dataset, run.stages[stage], out / stage).run(resume=True)
    policy.eval()
    config = EvalConfig(episodes=args.episodes, seed=args.eval_seed)
    eval_dir = out / "eval" / f"{args.episodes}ep_seed{args.eval_seed}"
    if not (eval_dir / "eval_info.json").exists():
        eval_dir.mkdir(parents=True, exist_ok=True)
        info = pipeline.evaluate_policy(policy, run, out, config, out_dir=eval_dir)
        print(json.dumps({"mean_task_pc_success": info["overall"]["mean_task_pc_success"]}))


if __name__ == "__main__":
    main()
