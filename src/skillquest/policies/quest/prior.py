"""Stage 2 — the skill prior: a decoder-only transformer over skill tokens.

    [task emb, obs emb (h steps)] <s> z^1 ... z^{n-1}  ──►  logits for z^1 ... z^n

One causal mask over the whole sequence; sinusoidal positions on the tokens only. Sampling
is autoregressive top-k with temperature and a key/value cache: each new token costs one
position's forward pass and the head runs on the last position only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest.nn import Transformer, sinusoidal_positions
from skillquest.nn.dropout import Dropout
from skillquest.nn.sampling import sample_categorical


class SkillPrior(nn.Module):
    def __init__(
        self,
        codebook_size: int,
        num_tokens: int,
        dim: int,
        layers: int,
        heads: int,
        attn_dropout: float,
        embed_dropout: float,
    ) -> None:
        super().__init__()
        self.codebook_size = codebook_size
        self.num_tokens = num_tokens
        self.start_token = codebook_size  # the embedding row after the codebook's
        self.token_emb = nn.Embedding(codebook_size + 1, dim)
        self.register_buffer("positions", sinusoidal_positions(num_tokens, dim), False)
        self.drop = Dropout(embed_dropout)
        self.transformer = Transformer(dim, layers, heads, attn_dropout, causal=True)
        self.head = nn.Linear(dim, codebook_size)

    def _embed(self, tokens: Tensor, start: int) -> Tensor:
        """Token embeddings plus positions start, start+1, ..."""
        return self.token_emb(tokens) + self.positions[start : start + tokens.shape[1]]

    def _start(self, batch: int, device: torch.device) -> Tensor:
        return torch.full((batch, 1), self.start_token, dtype=torch.long, device=device)

    def forward(self, context: Tensor, tokens: Tensor) -> Tensor:
        """Teacher forcing: context (B, C, D), target tokens (B, n) → logits (B, n, V)."""
        inputs = torch.cat([self._start(tokens.shape[0], tokens.device), tokens[:, :-1]], 1)
        x = torch.cat([context, self._embed(inputs, 0)], dim=1)
        h = self.transformer(self.drop(x))
        return self.head(h[:, context.shape[1] :])

    def pick(
        self,
        logits: Tensor,
        top_k: int,
        temperature: float,
        greedy: bool,
        generator: torch.Generator | None,
    ) -> Tensor:
        """One token per row from (B, V) logits: argmax, or top-k sampling at `temperature`."""
        logits = logits.float()
        if greedy:
            return logits.argmax(-1)
        values, indices = torch.topk(logits / temperature, min(top_k, logits.shape[-1]), -1)
        choice = sample_categorical(values, generator)
        return indices.gather(-1, choice[:, None]).squeeze(-1)

    @torch.no_grad()
    def sample(
        self,
        context: Tensor,
        top_k: int = 5,
        temperature: float = 1.0,
        greedy: bool = False,
        generator: torch.Generator | None = None,
        use_cache: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """Sample n skill tokens given the context → (tokens (B, n), logits (B, n, V))."""
        b = context.shape[0]
        x = torch.cat([context, self._embed(self._start(b, context.device), 0)], dim=1)
        cache = self.transformer.new_cache(x.shape[1] + self.num_tokens) if use_cache else None
        tokens, logits = [], []
        for i in range(self.num_tokens):
            h = self.transformer(self.drop(x), cache=cache)[:, -1]
            step_logits = self.head(h)
            token = self.pick(step_logits, top_k, temperature, greedy, generator)
            tokens.append(token)
            logits.append(step_logits)
            if i + 1 < self.num_tokens:
                new = self._embed(token[:, None], i + 1)
                x = new if use_cache else torch.cat([x, new], dim=1)
        return torch.stack(tokens, 1), torch.stack(logits, 1)

    def nll(self, logits: Tensor, tokens: Tensor) -> Tensor:
        return F.cross_entropy(logits.flatten(0, 1), tokens.flatten())
