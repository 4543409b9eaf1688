import dataclasses
import json

import pytest
import torch
from conftest import batch_for, tiny_policy

from skillquest.policies.quest import QuestConfig, QuestPolicy, quest_config
from skillquest.serialization import config_from_dict


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_cached_and_uncached_sampling_agree(preset):
    if preset == "paper":
        policy = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45))
    else:
        policy = tiny_policy()
    policy.eval()
    batch = batch_for(policy, b=5, with_actions=False)
    cached = policy.sample_tokens(batch, torch.Generator().manual_seed(3), use_cache=True)
    uncached = policy.sample_tokens(batch, torch.Generator().manual_seed(3), use_cache=False)
    assert torch.equal(cached[0], uncached[0])
    torch.testing.assert_close(cached[1], uncached[1], rtol=0, atol=1e-5)


def test_seeded_sampling_is_reproducible_and_greedy_is_deterministic():
    policy = tiny_policy().eval()
    batch = batch_for(policy, b=6, with_actions=False)
    a = policy.predict_action_chunk(batch, torch.Generator().manual_seed(1))
    b = policy.predict_action_chunk(batch, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.shape == (6, 32, 3)
    tokens = [policy.sample_tokens(batch, torch.Generator().manual_seed(s))[0] for s in range(4)]
    assert any(not torch.equal(tokens[0], t) for t in tokens[1:])  # it does sample
    policy.config.greedy = True
    greedy = [policy.sample_tokens(batch, torch.Generator().manual_seed(s))[0] for s in range(3)]
    assert all(torch.equal(greedy[0], t) for t in greedy)


def test_top_k_restricts_the_sampled_tokens():
    policy = tiny_policy(top_k=1).eval()
    batch = batch_for(policy, b=4, with_actions=False)
    tokens, logits, _ = policy.sample_tokens(batch, torch.Generator().manual_seed(0))
    assert torch.equal(tokens, logits.argmax(-1))


def train(policy, batch, stage, steps, lr=3e-3):
    policy.set_stage(stage)
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=lr)
    for _ in range(steps):
        loss, metrics = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return metrics


def test_prior_reaches_near_zero_nll_on_a_tiny_dataset():
    policy = tiny_policy(attn_dropout=0.0, embed_dropout=0.0)
    batch = batch_for(policy, b=4)
    train(policy, batch, "tokenizer", 30)
    metrics = train(policy, batch, "prior", 150)
    assert metrics["nll"] < 0.05, metrics
    assert metrics["token_accuracy"] == 1.0


def test_stages_freeze_the_right_parts():
    policy = tiny_policy()
    batch = batch_for(policy)
    before = {k: v.clone() for k, v in policy.tokenizer.state_dict().items()}
    train(policy, batch, "prior", 2)
    after = policy.tokenizer.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not any(p.requires_grad for p in policy.tokenizer.parameters())

    policy.set_stage("finetune")
    t = policy.tokenizer
    assert not any(
        p.requires_grad for m in (t.action_proj, t.conv, t.encoder) for p in m.parameters()
    )
    assert all(p.requires_grad for p in t.decoder.parameters())
    metrics = train(policy, batch, "finetune", 1)
    assert {"nll", "decoder_l1", "loss"} <= set(metrics)
    assert metrics["loss"] == pytest.approx(metrics["nll"] + 10 * metrics["decoder_l1"], rel=1e-4)

    frozen = tiny_policy(finetune_decoder=False)
    frozen.set_stage("finetune")
    assert not any(p.requires_grad for p in frozen.tokenizer.parameters())
    assert all(p.requires_grad for p in frozen.prior.parameters())


def test_prior_targets_come_from_the_tokenizer_in_eval_mode():
    policy = tiny_policy(tokenizer={"attn_dropout": 0.5})
    policy.train()
    actions = batch_for(policy)["actions"]
    targets = [policy.target_tokens(actions) for _ in range(3)]
    assert all(torch.equal(targets[0], t) for t in targets)
    assert policy.tokenizer.training  # its mode is restored
    assert torch.equal(targets[0], policy.tokenizer.eval().encode(actions))


class CountingPrior:
    def __init__(self, policy):
        self.calls = 0
        original = policy.prior.sample

        def sample(*args, **kwargs):
            self.calls += 1
            return original(*args, **kwargs)

        policy.prior.sample = sample


def test_select_action_replans_every_execution_horizon_in_chunk_order():
    policy = tiny_policy(execution_horizon=8).eval()
    batch = batch_for(policy, b=3, with_actions=False)
    torch.manual_seed(7)
    chunk = policy.predict_action_chunk(batch)
    counter = CountingPrior(policy)
    torch.manual_seed(7)
    policy.reset()
    actions = [policy.select_action(batch) for _ in range(8)]
    assert counter.calls == 1
    torch.testing.assert_close(torch.stack(actions, 1), chunk[:, :8], rtol=0, atol=1e-5)
    for _ in range(16):
        assert policy.select_action(batch).shape == (3, 3)
    assert counter.calls == 3  # 24 steps = 3 chunks of T_a = 8


def test_reset_of_some_rows_replans_only_those():
    policy = tiny_policy(execution_horizon=4).eval()
    batch = batch_for(policy, b=3, with_actions=False)
    policy.reset()
    first = policy.select_action(batch)
    sizes = []
    original = policy.predict_chunk

    def spy(sub, **kwargs):
        sizes.append(sub["task_id"].shape[0])
        return original(sub, **kwargs)

    policy.predict_chunk = spy
    policy.reset(torch.tensor([False, True, False]))
    second = policy.select_action(batch)
    assert sizes == [1]
    assert first.shape == second.shape == (3, 3)
    with pytest.raises(ValueError, match="reset"):
        policy.select_action(batch_for(policy, b=2, with_actions=False))


def test_save_load_gives_identical_outputs(tmp_path):
    policy = tiny_policy().eval()
    batch = batch_for(policy, b=4)
    policy.save_pretrained(tmp_path)
    loaded = QuestPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    a = policy.predict_action_chunk(batch, torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(batch, torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    policy.set_stage("prior")
    loaded.set_stage("prior")
    assert policy(batch)[0].item() == loaded(batch)[0].item()


def test_image_observations_and_text_task_embeddings():
    policy = tiny_policy(
        obs_shapes={"agentview_rgb": (3, 32, 32), "joint_states": (7,)},
        num_tasks=None,
        task_emb_dim=12,
        image_embed_dim=16,
        obs_history=2,
    )
    batch = batch_for(policy, b=2)
    for stage in ("tokenizer", "prior", "finetune"):
        policy.set_stage(stage)
        loss, _ = policy(batch)
        loss.backward()
    policy.eval()
    assert policy.predict_action_chunk(batch).shape == (2, 32, 3)


def test_observation_conditioned_decoder():
    policy = tiny_policy(tokenizer={"obs_conditioned_decoder": True})
    batch = batch_for(policy, b=2)
    policy.set_stage("tokenizer")
    loss, _ = policy(batch)
    loss.backward()
    assert policy.obs_encoder.proj.weight.grad is not None
    policy.eval()
    assert policy.predict_action_chunk(batch).shape == (2, 32, 3)


def test_bad_batches_name_what_is_wrong():
    policy = tiny_policy(stage="prior")
    batch = batch_for(policy)
    with pytest.raises(KeyError, match="'state' is missing"):
        policy({**batch, "obs": {"other": batch["obs"]["state"]}})
    with pytest.raises(ValueError, match=r"'state': expected \(B, h, 5\)"):
        policy({**batch, "obs": {"state": torch.randn(4, 1, 6)}})
    with pytest.raises(ValueError, match="task_id"):
        policy({**batch, "task_id": torch.tensor([0, 1, 2, 9])})
    with pytest.raises(ValueError, match=r"\(B, 32, 3\)"):
        policy({**batch, "actions": torch.randn(4, 32, 2)})
    with pytest.raises(ValueError, match="obs_history=1"):
        policy({**batch, "obs": {"state": torch.randn(4, 2, 5)}})


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        quest_config("huge", 3, {"state": (5,)}, num_tasks=2)
    with pytest.raises(ValueError, match=r"unknown config field.*prior_width"):
        quest_config("paper", 3, {"state": (5,)}, num_tasks=2, prior_width=3)
    with pytest.raises(ValueError, match="exactly one"):
        quest_config("paper", 3, {"state": (5,)})
    with pytest.raises(ValueError, match="execution_horizon"):
        quest_config("paper", 3, {"state": (5,)}, num_tasks=2, execution_horizon=40)
    with pytest.raises(ValueError, match="stage"):
        quest_config("paper", 3, {"state": (5,)}, num_tasks=2, stage="pretrain")


def test_presets_and_config_round_trip():
    small = quest_config("small", 4, {"obs_gt": (39,)}, num_tasks=10)
    paper = quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=10)
    assert paper.prior_dim == 384 and paper.tokenizer.encoder_dim == 256
    assert small.prior_dim < paper.prior_dim
    data = json.loads(json.dumps(dataclasses.asdict(small)))
    assert config_from_dict(QuestConfig, data) == small


def test_top_k_sampling_follows_the_softmax_of_the_top_k():
    policy = tiny_policy()
    logits = torch.tensor([[2.0, 1.0, 0.5, 0.0, -1.0, -3.0, 5.0]]).expand(40000, -1)
    generator = torch.Generator().manual_seed(0)
    drawn = policy.prior.pick(logits, top_k=5, temperature=1.0, greedy=False, generator=generator)
    top = torch.topk(logits[0], 5)
    expected = top.values.softmax(-1)
    observed = torch.stack([(drawn == i).float().mean() for i in top.indices])
    torch.testing.assert_close(observed, expected, rtol=0, atol=0.01)
    assert set(drawn.unique().tolist()) <= set(top.indices.tolist())


def test_bfloat16_inference():
    policy = tiny_policy().eval()
    batch = batch_for(policy, b=3, with_actions=False)
    reference = policy.predict_action_chunk(batch, torch.Generator().manual_seed(0))
    policy.to(torch.bfloat16)
    actions = policy.predict_action_chunk(batch, torch.Generator().manual_seed(0))
    assert actions.dtype == torch.bfloat16 and actions.shape == reference.shape
    assert torch.isfinite(actions.float()).all()


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_faster_inference_copies_stay_close_to_fp32_and_leave_it_alone(precision):
    policy = tiny_policy().eval()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    assert policy.for_inference("fp32") is policy
    fast = policy.for_inference(precision)
    assert fast is not policy
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in before.items())
    batch = batch_for(policy, b=4, with_actions=False)
    context = policy.context(policy.encode_obs(batch), batch)
    tokens = torch.randint(0, policy.prior.codebook_size, (4, policy.prior.num_tokens))
    with torch.no_grad():
        exact = policy.prior(context, tokens).softmax(-1)
        approx = fast.prior(context.to(fast.prior.head.weight.dtype), tokens).float().softmax(-1)
        decoded, decoded_fast = policy.tokenizer.decode(tokens), fast.tokenizer.decode(tokens)
    assert (exact - approx).abs().max() < 0.02  # next-token probabilities
    assert (decoded - decoded_fast.float()).abs().max() < 0.05  # actions in [-1, 1]
    assert fast.select_action(batch).dtype == torch.float32
    with pytest.raises(ValueError, match="inference precision must be one of"):
        policy.for_inference("fp8")
