import pytest
import torch
from conftest import assert_executes_chunks_in_order

from skillquest.policies.resnet_t import ResNetTPolicy, resnet_t_config

SHAPES = {"state": (5,)}


def tiny(**overrides) -> ResNetTPolicy:
    fields = {"dim": 32, "layers": 2, "heads": 2, "gmm_hidden": 32, "lowdim_embed_dim": 16}
    fields.update({"num_tasks": 3, "obs_history": 4, **overrides})
    return ResNetTPolicy(resnet_t_config("paper", 2, SHAPES, **fields))


def batch(b: int = 6, h: int = 4) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "obs": {"state": torch.randn(b, h, 5, generator=g)},
        "actions": torch.rand(b, 1, 2, generator=g) * 1.6 - 0.8,
        "task_id": torch.arange(b) % 3,
    }


def test_paper_preset_and_shapes():
    config = resnet_t_config("paper", 4, {"obs_gt": (39,)}, num_tasks=50)
    assert (config.dim, config.layers, config.obs_history, config.gmm_modes) == (256, 6, 10, 5)
    policy = tiny().eval()
    assert policy.predict_action_chunk(batch()).shape == (6, 1, 2)
    assert policy.select_action(batch()).shape == (6, 2)


def test_gmm_log_prob_matches_torch_distributions():
    policy = tiny()
    h = torch.randn(7, 32)
    action = torch.rand(7, 2) * 2 - 1
    logits, means, stds = policy.head(h)
    mixture = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(means, stds), 1),
    )
    torch.testing.assert_close(policy.head.log_prob(h, action), mixture.log_prob(action))


def test_loss_falls_when_overfitting_a_tiny_batch():
    policy = tiny(dropout=0.0)
    data = batch()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    first = policy(data)[0].item()
    for _ in range(300):
        loss, _ = policy(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first - 4.0, (first, loss.item())
    policy.eval()
    policy.config.greedy = True
    error = (policy.predict_action_chunk(data)[:, 0] - data["actions"][:, 0]).abs().mean()
    assert error < 0.05


def test_select_action_predicts_every_step():
    assert_executes_chunks_in_order(tiny().eval(), batch(), steps=5)


def test_sampling_is_reproducible_and_greedy_is_deterministic():
    policy = tiny().eval()
    data = batch()
    a = policy.predict_action_chunk(data, torch.Generator().manual_seed(4))
    b = policy.predict_action_chunk(data, torch.Generator().manual_seed(4))
    c = policy.predict_action_chunk(data, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, c)
    policy.config.greedy = True
    assert torch.equal(policy.predict_action_chunk(data), policy.predict_action_chunk(data))


def test_save_load_gives_identical_outputs(tmp_path):
    policy = tiny().eval()
    policy.save_pretrained(tmp_path)
    loaded = ResNetTPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    data = batch()
    assert torch.equal(
        loaded.predict_action_chunk(data, torch.Generator().manual_seed(0)),
        policy.predict_action_chunk(data, torch.Generator().manual_seed(0)),
    )
    assert loaded(data)[0].item() == policy(data)[0].item()


def test_bad_input_is_refused():
    policy = tiny()
    with pytest.raises(ValueError, match="obs_history=4"):
        policy({**batch(), "obs": {"state": torch.randn(6, 3, 5)}})
    with pytest.raises(ValueError, match=r"\(B, T, 2\)"):
        policy({**batch(), "actions": torch.zeros(6, 1, 3)})
    with pytest.raises(ValueError, match="unknown preset"):
        resnet_t_config("huge", 2, SHAPES, num_tasks=1)
