"""Diffusion Policy (Chi et al. 2023), as the QueST paper runs it: a 1-D convolutional UNet
denoises a chunk of actions, conditioned (FiLM) on the observation and task embeddings and
the diffusion step; DDIM from `diffusers` (100 training steps, squaredcos_cap_v2, 10
inference steps); an exponential moving average of the weights is what acts.

MetaWorld setting of the paper: predict 16 actions, execute 8, one observation.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from skillquest.nn import ObservationEncoder, TaskEncoder, sinusoidal_positions
from skillquest.policies.base import Batch, Policy, PolicyInputs, first_tensor
from skillquest.serialization import config_from_preset


@dataclass
class DiffusionConfig(PolicyInputs):
    obs_history: int = 1
    horizon: int = 16  # predicted actions (LIBERO in the paper: 32)
    execution_horizon: int = 8  # (LIBERO: 16)
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    groups: int = 8
    embed_dim: int = 256  # observation and task embeddings (each), diffusion-step embedding
    train_timesteps: int = 100
    inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    ema_decay: float = 0.995
    image_embed_dim: int = 256
    lowdim_embed_dim: int = 128

    def __post_init__(self) -> None:
        super().__post_init__()
        self.down_dims = tuple(self.down_dims)
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(
                f"horizon {self.horizon} must be divisible by 2^{len(self.down_dims) - 1} "
                f"(the UNet halves it {len(self.down_dims) - 1} times)"
            )
        if not 1 <= self.execution_horizon <= self.horizon:
            raise ValueError(f"execution_horizon must be in [1, horizon={self.horizon}]")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "down_dims": (64, 128, 256),
        "embed_dim": 128,
        "image_embed_dim": 128,
        "lowdim_embed_dim": 64,
    },
}


def diffusion_config(
    preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **overrides: Any
) -> DiffusionConfig:
    return config_from_preset(
        DiffusionConfig, PRESETS, preset, **overrides, action_dim=action_dim, obs_shapes=obs_shapes
    )


class ConvBlock(nn.Sequential):
    """Conv1d → GroupNorm → Mish, length-preserving; input (B, C, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first one's output (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.film(cond)[..., None].chunk(2, dim=1)
        return self.block2(self.block1(x) * scale + shift) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim: int, cond_dim: int, config: DiffusionConfig) -> None:
        super().__init__()
        d, k, g = config.embed_dim, config.kernel_size, config.groups
        self.register_buffer("step_table", sinusoidal_positions(config.train_timesteps, d), False)
        self.step_mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        cond = cond_dim + d
        dims = (action_dim, *config.down_dims)
        pairs = list(itertools.pairwise(dims))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(c_in, c_out, cond, k, g),
                        FiLMResBlock(c_out, c_out, cond, k, g),
                        nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, 2, 1),
                    ]
                )
            )
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cond, k, g) for _ in range(2)])
        self.up = nn.ModuleList()  # one upsampling per downsampling
        for c_in, c_out in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(2 * c_out, c_in, cond, k, g),
                        FiLMResBlock(c_in, c_in, cond, k, g),
                        nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            ConvBlock(dims[1], dims[1], k, g), nn.Conv1d(dims[1], action_dim, 1)
        )

    def forward(self, actions: Tensor, timestep: Tensor, cond: Tensor) -> Tensor:
        """Noisy actions (B, T, A), diffusion steps (B,), condition (B, C) → noise (B, T, A)."""
        cond = torch.cat([self.step_mlp(self.step_table[timestep]), cond], dim=-1)
        x = actions.transpose(1, 2)
        skips = []
        for block1, block2, down in self.down:
            x = block2(block1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, cond)
        for block1, block2, up in self.up:
            x = up(block2(block1(torch.cat([x, skips.pop()], dim=1), cond), cond))
        return self.final(x).transpose(1, 2)


class DiffusionPolicy(Policy):
    config_class = DiffusionConfig

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__()
        self.config = c = config
        self.obs_encoder = ObservationEncoder(
            c.obs_shapes, c.embed_dim, c.image_embed_dim, c.lowdim_embed_dim
        )
        self.task_encoder = TaskEncoder(c.embed_dim, c.num_tasks, c.task_emb_dim)
        self.unet = ConditionalUnet1D(c.action_dim, c.embed_dim * (1 + c.obs_history), c)
        # The weights that act: an exponential moving average, updated after every step.
        self.ema = copy.deepcopy(nn.ModuleDict(self._live())).requires_grad_(False)

    def _live(self) -> dict[str, nn.Module]:
        return {
            "obs_encoder": self.obs_encoder,
            "task_encoder": self.task_encoder,
            "unet": self.unet,
        }

    def set_obs_stats(self, stats: dict) -> None:
        for encoder in (self.obs_encoder, self.ema["obs_encoder"]):
            encoder.set_stats(stats)

    @property
    def sequence_length(self) -> int:
        return self.config.horizon

    def scheduler(self) -> Any:
        from diffusers import DDIMScheduler

        c = self.config
        return DDIMScheduler(
            num_train_timesteps=c.train_timesteps,
            beta_schedule=c.beta_schedule,
            clip_sample=True,
            prediction_type="epsilon",
        )

    def condition(self, batch: Batch, ema: bool) -> Tensor:
        """Task and observation embeddings, flattened: (B, embed_dim * (1 + h))."""
        modules = self.ema if ema else self._live()
        obs = self.encode_obs(batch, modules["obs_encoder"])
        return torch.cat([modules["task_encoder"](batch), obs.flatten(1)], dim=-1)

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        c = self.config
        actions = batch["actions"]
        if actions.ndim != 3 or actions.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(
                f"actions must be (B, {c.horizon}, {c.action_dim}), got {tuple(actions.shape)}"
            )
        noise = torch.randn_like(actions)
        t = torch.randint(0, c.train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = self.scheduler().add_noise(actions, noise, t)
        loss = F.mse_loss(self.unet(noisy, t, self.condition(batch, ema=False)), noise)
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def after_optimizer_step(self) -> None:
        decay = self.config.ema_decay
        for name, module in self._live().items():
            target = self.ema[name]
            for p_ema, p in zip(target.parameters(), module.parameters(), strict=True):
                p_ema.lerp_(p, 1.0 - decay)
            for b_ema, b in zip(target.buffers(), module.buffers(), strict=True):
                b_ema.copy_(b)

    @torch.no_grad()
    def predict_chunk(self, batch: Batch, generator: torch.Generator | None = None) -> Tensor:
        """DDIM sampling with the EMA weights: (B, horizon, A)."""
        c = self.config
        cond = self.condition(batch, ema=True)
        b = first_tensor(batch).shape[0]
        x = torch.randn(b, c.horizon, c.action_dim, generator=generator, device=cond.device)
        scheduler = self.scheduler()
        scheduler.set_timesteps(c.inference_steps)
        for t in scheduler.timesteps:
            steps = torch.full((b,), int(t), dtype=torch.long, device=cond.device)
            eps = self.ema["unet"](x.to(cond.dtype), steps, cond)
            x = scheduler.step(eps, t, x, generator=generator).prev_sample
        return x.to(cond.dtype)
