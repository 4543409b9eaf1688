import pytest
import torch
from conftest import assert_executes_chunks_in_order

from skillquest.policies.act import ACTPolicy, act_config

SHAPES = {"state": (5,)}


def tiny(**overrides) -> ACTPolicy:
    fields = {"dim": 32, "heads": 2, "encoder_layers": 1, "decoder_layers": 2, "cvae_layers": 1}
    fields.update({"num_tasks": 3, "chunk_size": 8, "lowdim_embed_dim": 16, **overrides})
    return ACTPolicy(act_config("paper", 2, SHAPES, **fields))


def batch(b: int = 6) -> dict:
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, 8)
    phase = torch.rand(b, 1, 1, generator=g) * 6
    return {
        "obs": {"state": phase.expand(b, 1, 5) + 0.1 * torch.randn(b, 1, 5, generator=g)},
        "actions": torch.sin(phase + 3 * t[None, :, None]).expand(b, 8, 2).contiguous() * 0.8,
        "action_is_pad": torch.zeros(b, 8, dtype=torch.bool),
        "task_id": torch.arange(b) % 3,
    }


def test_paper_preset_and_shapes():
    config = act_config("paper", 4, {"obs_gt": (39,)}, num_tasks=50)
    assert (config.dim, config.heads, config.encoder_layers, config.decoder_layers) == (
        256,
        8,
        4,
        7,
    )
    assert (config.cvae_layers, config.kl_weight, config.chunk_size) == (4, 10.0, 16)
    policy = tiny().eval()
    assert policy.predict_action_chunk(batch()).shape == (6, 8, 2)
    _, metrics = tiny()(batch())
    assert {"l1", "kl", "loss"} <= set(metrics)
    assert metrics["loss"] == pytest.approx(metrics["l1"] + 10 * metrics["kl"], rel=1e-4)


def test_loss_falls_when_overfitting_a_tiny_batch():
    torch.manual_seed(0)
    policy = tiny(dropout=0.0, kl_weight=0.1)
    data = batch()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    first = policy(data)[1]["l1"]
    for _ in range(200):
        loss, metrics = policy(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert metrics["l1"] < 0.3 * first, (first, metrics["l1"])


def test_padded_actions_do_not_count():
    policy = tiny(dropout=0.0).eval()
    # Pin the style latent at 0 so that only the decoder's L1 depends on the actions.
    policy.posterior = lambda actions: (torch.zeros(6, 32), torch.full((6, 32), -80.0))
    data = batch()
    changed = {**data, "actions": data["actions"].clone()}
    changed["actions"][:, 5:] = 0.9
    assert policy(data)[1]["l1"] != policy(changed)[1]["l1"]
    data["action_is_pad"][:, 5:] = True
    changed["action_is_pad"][:, 5:] = True
    assert policy(data)[1]["l1"] == pytest.approx(policy(changed)[1]["l1"], rel=1e-6)


def test_select_action_executes_two_actions_per_chunk_in_order():
    assert_executes_chunks_in_order(tiny().eval(), batch(), steps=6)


def test_inference_is_deterministic_and_save_load_round_trips(tmp_path):
    policy = tiny().eval()
    data = batch()
    assert torch.equal(policy.predict_action_chunk(data), policy.predict_action_chunk(data))
    policy.save_pretrained(tmp_path)
    loaded = ACTPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    assert torch.equal(loaded.predict_action_chunk(data), policy.predict_action_chunk(data))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\(B, 8, 2\)"):
        tiny()({**batch(), "actions": torch.zeros(6, 16, 2)})
    with pytest.raises(ValueError, match="execution_horizon"):
        act_config("paper", 2, SHAPES, num_tasks=1, execution_horizon=20)
