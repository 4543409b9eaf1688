import json
import math

import pytest
import torch
from conftest import smooth_actions, tiny_tokenizer

from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.tokenizer import FSQ_LEVELS, SkillTokenizer, TokenizerConfig, conv_plan


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_paper_defaults_and_parameter_counts():
    tokenizer = SkillTokenizer(TokenizerConfig(action_dim=4))
    assert tokenizer.codebook_size == 1000
    assert tokenizer.num_tokens == 8
    assert conv_plan(4) == ((5, 3, 3), (2, 2, 1))
    tokenizer.eval()
    actions = torch.rand(2, 32, 4) * 2 - 1
    tokens = tokenizer.encode(actions)
    assert tokens.shape == (2, 8) and tokens.dtype == torch.long
    assert tokenizer.decode(tokens).shape == (2, 32, 4)
    # The authors' implementation: tokenizer 6.52 M parameters for A=4, prior 11.42 M.
    assert abs(n_params(tokenizer) - 6.52e6) / 6.52e6 < 0.05
    policy = QuestPolicy(quest_config("paper", 4, {"obs_gt": (39,)}, num_tasks=45))
    assert abs(n_params(policy.prior) - 11.42e6) / 11.42e6 < 0.05


@pytest.mark.parametrize("factor", [1, 2, 4, 8])
def test_downsampling_factor_gives_T_over_F_tokens(factor):
    tokenizer = tiny_tokenizer(downsample_factor=factor).eval()
    tokens = tokenizer.encode(smooth_actions(2, 32, 3))
    assert tokens.shape == (2, 32 // factor)
    assert tokenizer.decode(tokens).shape == (2, 32, 3)


@pytest.mark.parametrize("size", sorted(FSQ_LEVELS))
def test_codebook_size_table(size):
    tokenizer = tiny_tokenizer(codebook_size=size)
    assert tokenizer.codebook_size == torch.tensor(FSQ_LEVELS[size]).prod().item()
    assert 0.8 * size <= tokenizer.codebook_size <= 1.1 * size


@pytest.mark.parametrize("factor", [1, 2, 4, 8])
def test_encoder_is_causal(factor):
    tokenizer = tiny_tokenizer(downsample_factor=factor, attn_dropout=0.0).eval()
    actions = smooth_actions(3, 32, 3)
    latents = tokenizer.encode_latents(actions)
    tokens = tokenizer.encode(actions)
    for k in range(1, 32):
        changed = actions.clone()
        changed[:, k:] = torch.rand_like(changed[:, k:]) * 2 - 1
        new_latents = tokenizer.encode_latents(changed)
        new_tokens = tokenizer.encode(changed)
        for i in range(tokenizer.num_tokens):
            if tokenizer.token_receptive_field_end(i) < k:
                assert torch.equal(new_latents[:, i], latents[:, i]), (k, i)
                assert torch.equal(new_tokens[:, i], tokens[:, i]), (k, i)
        # The token whose block holds step k does change: the field ends where it says.
        i = k // factor
        assert not torch.allclose(new_latents[:, i], latents[:, i])


def test_non_causal_encoder_sees_the_future():
    tokenizer = tiny_tokenizer(causal_encoder=False, attn_dropout=0.0).eval()
    actions = smooth_actions(3, 32, 3)
    changed = actions.clone()
    changed[:, 28:] = 1.0
    before, after = tokenizer.encode_latents(actions), tokenizer.encode_latents(changed)
    assert not torch.allclose(before[:, 0], after[:, 0])


@pytest.mark.parametrize("causal", [True, False])
def test_decoder_causal_mask(causal):
    tokenizer = tiny_tokenizer(causal_decoder=causal, attn_dropout=0.0).eval()
    memory = torch.randn(2, tokenizer.num_tokens, 32)
    queries = tokenizer.queries.expand(2, -1, -1).clone()
    out = tokenizer.decoder(queries, memory=memory)
    for t in (0, 7, 20, 30):
        perturbed = queries.clone()
        perturbed[:, t + 1 :] += torch.randn_like(perturbed[:, t + 1 :])
        new = tokenizer.decoder(perturbed, memory=memory)
        if causal:
            torch.testing.assert_close(new[:, : t + 1], out[:, : t + 1], rtol=0, atol=1e-6)
        else:
            assert not torch.allclose(new[:, : t + 1], out[:, : t + 1])


def test_partial_decode_equals_prefix_of_full_decode():
    tokenizer = tiny_tokenizer().eval()
    tokens = tokenizer.encode(smooth_actions(2, 32, 3))
    full = tokenizer.decode(tokens)
    torch.testing.assert_close(tokenizer.decode(tokens, steps=8), full[:, :8], rtol=0, atol=1e-5)


def test_mirrored_decoder_is_causal_in_tokens():
    tokenizer = tiny_tokenizer(decoder_type="mirrored", attn_dropout=0.0).eval()
    codes = torch.randn(2, tokenizer.num_tokens, 32)
    out = tokenizer.decode_codes(codes)
    assert out.shape == (2, 32, 3)
    changed = codes.clone()
    changed[:, 5:] += 1.0
    new = tokenizer.decode_codes(changed)
    torch.testing.assert_close(new[:, : 5 * 4], out[:, : 5 * 4], rtol=0, atol=1e-6)
    assert not torch.allclose(new[:, 5 * 4 :], out[:, 5 * 4 :])


def test_vq_ablation_adds_commitment_loss():
    tokenizer = tiny_tokenizer(quantizer="vq", codebook_size=64, vq_codebook_dim=16)
    out = tokenizer(smooth_actions(4, 32, 3))
    assert tokenizer.codebook_size == 64
    assert out.metrics["aux_loss"] > 0
    assert out.loss.item() == pytest.approx(
        out.metrics["recon_l1"] + out.metrics["aux_loss"], rel=1e-5
    )


def test_metrics_count_codebook_usage():
    tokenizer = tiny_tokenizer()
    out = tokenizer(smooth_actions(4, 32, 3))
    unique = out.tokens.unique().numel()
    assert out.metrics["codebook_usage"] == pytest.approx(unique / tokenizer.codebook_size)
    per_row = sum(row.unique().numel() for row in out.tokens) / (4 * tokenizer.num_tokens)
    assert out.metrics["unique_codes_per_sequence"] == pytest.approx(per_row, rel=1e-6)


def test_encode_decode_round_trip_matches_forward():
    tokenizer = tiny_tokenizer().eval()
    actions = smooth_actions(3, 32, 3)
    out = tokenizer(actions)
    torch.testing.assert_close(tokenizer.decode(tokenizer.encode(actions)), out.reconstruction)


def test_overfits_smooth_trajectories():
    torch.manual_seed(0)
    tokenizer = SkillTokenizer(
        TokenizerConfig(
            action_dim=3,
            encoder_dim=64,
            decoder_dim=64,
            encoder_layers=1,
            decoder_layers=2,
            attn_dropout=0.0,
        )
    )
    actions = smooth_actions(4, 32, 3)
    steps = 300
    optimizer = torch.optim.AdamW(tokenizer.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: min((s + 1) / 20, 0.5 * (1 + math.cos(math.pi * s / steps)))
    )
    for _ in range(steps):
        out = tokenizer(actions)
        optimizer.zero_grad()
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(tokenizer.parameters(), 1.0)
        optimizer.step()
        schedule.step()
    tokenizer.eval()
    l1 = (tokenizer.decode(tokenizer.encode(actions)) - actions).abs().mean().item()
    assert l1 < 0.02, l1


def test_save_load_gives_identical_outputs(tmp_path):
    tokenizer = tiny_tokenizer(quantizer="vq", codebook_size=64).eval()
    actions = smooth_actions(3, 32, 3)
    tokenizer(actions)  # VQ initializes its codebook on first use: save the used state
    tokenizer.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["model"] == "SkillTokenizer"
    loaded = SkillTokenizer.from_pretrained(tmp_path).eval()
    assert loaded.config == tokenizer.config
    assert torch.equal(loaded.encode(actions), tokenizer.encode(actions))
    torch.testing.assert_close(loaded(actions).reconstruction, tokenizer(actions).reconstruction)


@pytest.mark.parametrize(
    ("actions", "error", "message"),
    [
        (torch.zeros(2, 32, 4), ValueError, r"\(B, 32, 3\)"),
        (torch.zeros(2, 16, 3), ValueError, r"sequence_length"),
        (torch.full((2, 32, 3), float("nan")), ValueError, "NaN"),
        (torch.zeros(2, 32, 3, dtype=torch.long), TypeError, "float tensor"),
    ],
)
def test_bad_actions_are_refused(actions, error, message):
    with pytest.raises(error, match=message):
        tiny_tokenizer().encode(actions)


def test_bad_tokens_are_refused():
    tokenizer = tiny_tokenizer()
    with pytest.raises(ValueError, match=r"\(B, 8\)"):
        tokenizer.decode(torch.zeros(2, 7, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[0, 1000\)"):
        tokenizer.decode(torch.full((2, 8), 1000))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"downsample_factor": 3}, "downsample_factor"),
        ({"sequence_length": 30}, "multiple"),
        ({"codebook_size": 100}, "codebook_size 100"),
        ({"quantizer": "rvq"}, "quantizer"),
        ({"decoder_type": "mirrored", "obs_conditioned_decoder": True}, "mirrored"),
    ],
)
def test_bad_config_is_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        TokenizerConfig(action_dim=3, **fields)


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"config\.json"):
        SkillTokenizer.from_pretrained(tmp_path)
    tiny_tokenizer().save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"model\.safetensors"):
        SkillTokenizer.from_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["config"]["encoder_width"] = 3
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"unknown config field.*encoder_width"):
        SkillTokenizer.load_config(tmp_path)


def test_fsq_rounds_in_fp32_under_cpu_bf16_autocast():
    """Under the trainer's bf16 autocast the tokens must be those of fp32 latents: FSQ's
    bound and rounding run in fp32 (only the matrix products around it are bf16)."""
    from conftest import smooth_actions

    tokenizer = tiny_tokenizer().eval()
    actions = smooth_actions(64, 32, 3)
    with torch.no_grad():
        latents = tokenizer.encode_latents(actions)
        exact = tokenizer.quantize(latents)[1]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            under_autocast = tokenizer.quantize(latents)[1]
            projected = tokenizer.quantizer.project_in(latents)
    assert projected.dtype == torch.bfloat16  # autocast is on around FSQ
    assert torch.equal(exact, under_autocast)
