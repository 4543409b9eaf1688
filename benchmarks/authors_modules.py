"""The authors' QueST modules (pairlab/QueST) with the paper's hyperparameters (their
config/algo/quest.yaml) for MetaWorld state: imported from their checkout, never copied.
No dependencies of ours, so that their environment can import it (like timing.py)."""

from __future__ import annotations

import sys

import torch


def authors_modules(authors_src: str) -> tuple[torch.nn.Module, ...]:
    """SkillVAE, SkillGPT, a task embedding (45 tasks) and the 39-d state projection."""
    sys.path.insert(0, authors_src)
    from quest.algos.quest_modules.skill_gpt import SkillGPT
    from quest.algos.quest_modules.skill_vae import SkillVAE

    vae = SkillVAE(
        action_dim=4, encoder_dim=256, decoder_dim=256, skill_block_size=32,
        downsample_factor=4, attn_pdrop=0.1, use_causal_encoder=True, use_causal_decoder=True,
        encoder_heads=4, encoder_layers=2, decoder_heads=4, decoder_layers=4, vq_type="fsq",
        fsq_level=None, codebook_dim=512, codebook_size=1024,
    )  # fmt: skip
    gpt = SkillGPT(
        action_dim=4, start_token=1000, vocab_size=1000, block_size=8, n_layer=6, n_head=6,
        n_embd=384, attn_pdrop=0.1, embd_pdrop=0.1, beam_size=5, temperature=1.0, device="cpu",
    )  # fmt: skip
    return vae, gpt, torch.nn.Embedding(45, 384), torch.nn.Linear(39, 384)
