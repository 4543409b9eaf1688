"""Task embeddings from instructions (LIBERO's language conditioning): a frozen text encoder
run once per task, the result cached in the run folder (`task_embs.safetensors`).

Encoders:
- `clip`: the text tower of CLIP (the paper's choice; `openai/clip-vit-base-patch32`, 512-d),
  from a local folder or a hub id; needs `transformers` (the `libero` extra) and the weights.
- `hash`: a bag of hashed words, 512-d, no weights and no download. It tells tasks apart by
  their words (like a learned per-task embedding, not like a language model): the choice for
  machines without the CLIP weights and for tests.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

ENCODERS = ("clip", "hash")
CLIP_MODEL = "openai/clip-vit-base-patch32"
HASH_DIM = 512
CACHE_NAME = "task_embs.safetensors"


def hash_embedding(instruction: str, dim: int = HASH_DIM) -> Tensor:
    """Sum of one fixed random unit vector per lower-cased word, normalized."""
    total = torch.zeros(dim)
    for word in re.findall(r"[a-z0-9]+", instruction.lower()):
        seed = int.from_bytes(hashlib.blake2b(word.encode(), digest_size=8).digest(), "little")
        g = torch.Generator().manual_seed(seed & (2**63 - 1))
        total += torch.randn(dim, generator=g)
    if not total.any():
        raise ValueError(f"instruction {instruction!r} has no words to embed")
    return total / total.norm()


def clip_embeddings(instructions: Sequence[str], model: str = CLIP_MODEL) -> Tensor:
    """(N, 512) CLIP text features, the authors' way (tokens padded to 25)."""
    try:
        from transformers import AutoTokenizer, CLIPTextModelWithProjection
    except ImportError as e:
        raise ImportError(
            "the clip text encoder needs transformers: pip install 'skillquest[libero]'"
        ) from e
    try:
        tokenizer = AutoTokenizer.from_pretrained(model)
        encoder = CLIPTextModelWithProjection.from_pretrained(model).eval()
    except OSError as e:
        raise FileNotFoundError(
            f"CLIP text encoder {model!r} is neither a local folder nor downloadable here "
            f"({e.__class__.__name__}). Give a folder holding the model (config.json, weights, "
            "tokenizer files), or use the offline encoder 'hash'."
        ) from e
    tokens = tokenizer(
        list(instructions),
        padding="max_length",
        max_length=25,
        truncation=True,
        return_tensors="pt",
    )
    with torch.no_grad():
        return encoder(**tokens).text_embeds.float()


def embed_instructions(
    instructions: Sequence[str],
    encoder: str = "clip",
    model: str = CLIP_MODEL,
    cache_dir: str | Path | None = None,
) -> dict[str, Tensor]:
    """One embedding per instruction. With `cache_dir`, they are read from (or written to)
    its task_embs.safetensors, so the encoder runs once per run folder."""
    import safetensors.torch

    if encoder not in ENCODERS:
        raise ValueError(f"unknown text encoder {encoder!r}; choose one of {ENCODERS}")
    unique = sorted(set(instructions))
    settings = {"encoder": encoder, "model": model if encoder == "clip" else ""}
    path = Path(cache_dir) / CACHE_NAME if cache_dir is not None else None
    if path is not None and path.is_file():
        with safetensors.safe_open(path, "pt") as f:
            meta = f.metadata() or {}
            cached = json.loads(meta.get("instructions", "[]"))
            if json.loads(meta.get("settings", "{}")) == settings and set(unique) <= set(cached):
                embs = f.get_tensor("embeddings")
                return {t: embs[cached.index(t)] for t in unique}
    if encoder == "clip":
        embs = clip_embeddings(unique, model)
    else:
        embs = torch.stack([hash_embedding(t) for t in unique])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        metadata = {"instructions": json.dumps(unique), "settings": json.dumps(settings)}
        safetensors.torch.save_file({"embeddings": embs.contiguous()}, tmp, metadata=metadata)
        tmp.replace(path)
    return {t: embs[i] for i, t in enumerate(unique)}
