import pytest
import torch
from conftest import assert_executes_chunks_in_order

from skillquest.policies.vqbet import VQBeTPolicy, focal_loss, vqbet_config

SHAPES = {"state": (5,)}


def tiny(**overrides) -> VQBeTPolicy:
    fields = {"vq_latent_dim": 16, "vq_hidden": 32, "gpt_dim": 24, "gpt_layers": 2}
    fields.update({"gpt_heads": 2, "gpt_out_dim": 32, "lowdim_embed_dim": 8, "vq_codes": 8})
    fields.update({"num_tasks": 3, "obs_history": 3, **overrides})
    return VQBeTPolicy(vqbet_config("paper", 2, SHAPES, **fields))


def batch(b: int = 6) -> dict:
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, 5)
    phase = torch.rand(b, 1, 1, generator=g) * 6
    return {
        "obs": {"state": phase.expand(b, 3, 5).contiguous()},
        "actions": (torch.sin(phase + 2 * t[None, :, None]) * 0.8).expand(b, 5, 2).contiguous(),
        "task_id": torch.arange(b) % 3,
    }


def train(policy, data, stage, steps, lr=3e-3):
    policy.set_stage(stage)
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=lr)
    history = []
    for _ in range(steps):
        loss, metrics = policy(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(metrics)
    return history


def test_paper_preset_and_shapes():
    config = vqbet_config("paper", 4, {"obs_gt": (39,)}, num_tasks=50)
    assert (config.vq_groups, config.vq_codes, config.chunk_size) == (2, 32, 5)
    assert (config.gpt_layers, config.gpt_heads, config.gpt_dim, config.obs_history) == (
        6,
        6,
        120,
        10,
    )
    assert (config.focal_gamma, config.secondary_code_weight, config.offset_weight) == (
        2.0,
        0.5,
        100.0,
    )
    policy = tiny().eval()
    assert policy.predict_action_chunk(batch()).shape == (6, 5, 2)


def test_focal_loss_is_cross_entropy_at_gamma_zero_and_smaller_above():
    logits, target = torch.randn(10, 8), torch.randint(0, 8, (10,))
    ce = torch.nn.functional.cross_entropy(logits, target)
    torch.testing.assert_close(focal_loss(logits, target, 0.0), ce)
    assert focal_loss(logits, target, 2.0) < ce


def test_two_phases_freeze_each_other_and_losses_fall():
    torch.manual_seed(0)
    policy = tiny(dropout=0.0)
    data = batch()
    vq = train(policy, data, "vq", 100)
    assert vq[-1]["recon_l1"] < 0.5 * vq[0]["recon_l1"]
    frozen = {k: v.clone() for k, v in policy.rvq.state_dict().items()}
    encoder = [p.clone() for p in policy.action_encoder.parameters()]
    gpt = train(policy, data, "gpt", 150)
    assert gpt[-1]["loss"] < 0.5 * gpt[0]["loss"]
    assert all(torch.equal(frozen[k], v) for k, v in policy.rvq.state_dict().items())
    assert all(
        torch.equal(a, b) for a, b in zip(encoder, policy.action_encoder.parameters(), strict=True)
    )
    policy.eval()
    policy.config.greedy = True
    error = (policy.predict_action_chunk(data) - data["actions"]).abs().mean()
    assert error < 0.1


def test_select_action_executes_two_of_five_in_order():
    assert_executes_chunks_in_order(tiny().eval(), batch(), steps=6)


def test_sampling_is_reproducible_and_save_load_round_trips(tmp_path):
    policy = tiny().eval()
    data = batch()
    a = policy.predict_action_chunk(data, torch.Generator().manual_seed(1))
    assert torch.equal(a, policy.predict_action_chunk(data, torch.Generator().manual_seed(1)))
    policy.save_pretrained(tmp_path)
    loaded = VQBeTPolicy.from_pretrained(tmp_path).eval()
    assert torch.equal(a, loaded.predict_action_chunk(data, torch.Generator().manual_seed(1)))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\(B, 5, 2\)"):
        tiny()({**batch(), "actions": torch.zeros(6, 4, 2)})
    with pytest.raises(ValueError, match="no stage"):
        tiny().set_stage("finetune")
