import pytest
import torch
from conftest import assert_executes_chunks_in_order

from skillquest.policies.diffusion import DiffusionPolicy, diffusion_config

SHAPES = {"state": (5,)}


def tiny(**overrides) -> DiffusionPolicy:
    fields = {"down_dims": (16, 32), "embed_dim": 16, "groups": 4, "lowdim_embed_dim": 8}
    fields.update({"num_tasks": 3, "horizon": 8, "execution_horizon": 4, **overrides})
    return DiffusionPolicy(diffusion_config("paper", 2, SHAPES, **fields))


def batch(b: int = 6) -> dict:
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, 8)
    phase = torch.rand(b, 1, 1, generator=g) * 6
    return {
        "obs": {"state": phase.expand(b, 1, 5).contiguous()},
        "actions": (torch.sin(phase + 3 * t[None, :, None]) * 0.8).expand(b, 8, 2).contiguous(),
        "task_id": torch.arange(b) % 3,
    }


def test_paper_preset_and_shapes():
    config = diffusion_config("paper", 4, {"obs_gt": (39,)}, num_tasks=50)
    assert config.down_dims == (256, 512, 1024)
    assert (config.horizon, config.execution_horizon, config.obs_history) == (16, 8, 1)
    assert (config.train_timesteps, config.inference_steps) == (100, 10)
    assert config.beta_schedule == "squaredcos_cap_v2"
    policy = tiny().eval()
    assert policy.predict_action_chunk(batch()).shape == (6, 8, 2)
    paper = DiffusionPolicy(config)
    noisy = torch.randn(2, 16, 4)
    cond = torch.randn(2, 256 * 2)
    assert paper.unet(noisy, torch.tensor([0, 99]), cond).shape == (2, 16, 4)


def test_loss_falls_and_the_ema_follows():
    torch.manual_seed(0)
    policy = tiny(ema_decay=0.9)
    data = batch()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    before = [p.clone() for p in policy.ema.parameters()]
    losses = []
    for _ in range(150):
        loss, _ = policy(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.after_optimizer_step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.ema.parameters(), strict=True))
    assert not any(p.requires_grad for p in policy.ema.parameters())


def test_sampling_is_reproducible_from_a_generator():
    policy = tiny().eval()
    data = batch()
    a = policy.predict_action_chunk(data, torch.Generator().manual_seed(2))
    b = policy.predict_action_chunk(data, torch.Generator().manual_seed(2))
    c = policy.predict_action_chunk(data, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.abs().max() <= 1.0  # DDIM clips the predicted sample


def test_select_action_executes_the_chunk_in_order():
    assert_executes_chunks_in_order(tiny().eval(), batch(), steps=8)


def test_save_load_gives_identical_outputs(tmp_path):
    policy = tiny().eval()
    policy.set_obs_stats({"state": {"mean": torch.ones(5), "std": torch.full((5,), 2.0)}})
    policy.save_pretrained(tmp_path)
    loaded = DiffusionPolicy.from_pretrained(tmp_path).eval()
    data = batch()
    assert torch.equal(
        loaded.predict_action_chunk(data, torch.Generator().manual_seed(0)),
        policy.predict_action_chunk(data, torch.Generator().manual_seed(0)),
    )


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\(B, 8, 2\)"):
        tiny()({**batch(), "actions": torch.zeros(6, 16, 2)})
    with pytest.raises(ValueError, match="divisible"):
        diffusion_config("paper", 2, SHAPES, num_tasks=1, horizon=18)
