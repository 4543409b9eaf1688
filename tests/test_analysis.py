import json
import math

import pytest
import torch
from conftest import write_synthetic_demos

from skillquest.analysis.skills import (
    analyze,
    codebook_usage,
    encode_windows,
    rank_correlation,
    task_groups,
)
from skillquest.data.dataset import DemoDataset
from skillquest.pipeline import task_ids
from skillquest.policies.quest import QuestPolicy, quest_config


def test_codebook_usage_counts_codes_and_perplexity():
    tokens = torch.tensor([[0, 0, 1, 1], [2, 2, 3, 3]])
    usage = codebook_usage(tokens, codebook_size=8)
    assert usage["counts"][:4] == [2, 2, 2, 2] and sum(usage["counts"]) == 8
    assert usage["used_fraction"] == 0.5
    assert math.isclose(usage["perplexity"], 4.0)  # four codes used equally often
    skewed = codebook_usage(torch.tensor([[0, 0, 0, 1]]), codebook_size=8)
    assert 1.0 < skewed["perplexity"] < 2.0


def test_task_groups_keep_families_of_several_tasks():
    groups = task_groups(["push-back", "push-wall", "reach", "door-open", "door-close", "push"])
    expected = {"push": ["push-back", "push-wall", "push"], "door": ["door-open", "door-close"]}
    assert groups == expected


def _policy_and_data(tmp_path, tasks):
    files = write_synthetic_demos(tmp_path, tasks, demos=3, steps=40)
    config = quest_config(
        "small", 4, {"obs_gt": (39,)}, num_tasks=50, tokenizer={"encoder_layers": 1}
    )
    policy = QuestPolicy(config)
    return policy, DemoDataset(files, ("obs_gt",), task_ids())


def test_windows_are_encoded_with_their_task_progress_and_unpadded_error(tmp_path):
    policy, data = _policy_and_data(tmp_path, ("push-back",))
    starts = torch.tensor([0, 20, 39])  # the first, a middle and the last step of demo 0
    out = encode_windows(policy.tokenizer, data, starts)
    assert out["tokens"].shape == (3, 8) and out["codes"].shape[0] == 3
    torch.testing.assert_close(out["progress"], torch.tensor([0.0, 20 / 39, 1.0]))
    # The last window has one real step: its error is that step's, padding excluded.
    batch = data.batch(starts[2:])
    with torch.no_grad():
        policy.tokenizer.eval()
        decoded = policy.tokenizer.decode(policy.tokenizer.encode(batch["actions"]))
    expected = (decoded[0, 0] - batch["actions"][0, 0]).abs().mean()
    torch.testing.assert_close(out["l1"][2], expected)


def test_analyze_writes_figures_and_per_task_summaries(tmp_path):
    (tmp_path / "train").mkdir()
    policy, data = _policy_and_data(tmp_path / "train", ("push-back", "push-wall"))
    (tmp_path / "held").mkdir()
    _, heldout = _policy_and_data(tmp_path / "held", ("sweep",))
    summary = analyze(policy, data, tmp_path / "out", heldout, max_windows=60)
    for name in ("skill_space.png", "codebook_usage.png", "reconstruction.png", "summary.md"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    assert set(summary["reconstruction_l1"]["training"]) == {"push-back", "push-wall"}
    assert set(summary["reconstruction_l1"]["held-out"]) == {"sweep"}
    assert summary["windows"] == 60 and 0 < summary["codebook_used_fraction"] <= 1
    assert summary["tsne_groups"] == {"push": ["push-back", "push-wall"]}
    assert "success %" not in (tmp_path / "out" / "summary.md").read_text()


def test_success_per_task_is_set_beside_the_reconstruction(tmp_path):
    policy, data = _policy_and_data(tmp_path, ("push-back", "push-wall"))
    success = {"push-back": 40.0, "push-wall": 90.0, "reach": 10.0}
    summary = analyze(policy, data, tmp_path / "out", max_windows=60, success=success)
    text = (tmp_path / "out" / "summary.md").read_text()
    assert "| training | push-back |" in text and "| 40 |" in text and "| 90 |" in text
    assert summary["success_vs_reconstruction"] == {"tasks": 2, "spearman": None, "p": None}


def test_rank_correlation_of_reconstruction_and_success():
    l1 = {"a": 0.1, "b": 0.2, "c": 0.3, "d": 0.4}
    worse_is_lower = rank_correlation(l1, {"a": 90.0, "b": 70.0, "c": 60.0, "d": 10.0, "e": 5.0})
    assert worse_is_lower["tasks"] == 4 and worse_is_lower["spearman"] == -1.0
    assert rank_correlation(l1, {"a": 1.0, "b": 2.0, "c": 3.0, "d": 4.0})["spearman"] == 1.0


def test_analyzing_a_folder_that_is_no_run_is_a_clear_error(tmp_path):
    from skillquest.analysis.skills import analyze_run

    with pytest.raises(FileNotFoundError):
        analyze_run(tmp_path / "no-run")
