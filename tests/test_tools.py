"""Users' tools: TensorBoard / W&B tracking, training plots, the Hub, a fast CLI."""

import json
import subprocess
import sys
import time

import pytest
from conftest import write_synthetic_demos

from skillquest.tracking import Tracker, parse_log_to

TRAIN = ["--batch-size", "8", "--steps", "tokenizer=4,prior=4", "--checkpoint-every", "2"]


def tiny_args(data, run):
    """A run on synthetic MetaWorld-shaped demos (no simulator), a tiny QueST."""
    config = ["tokenizer.encoder_dim=32", "tokenizer.decoder_dim=32", "prior_dim=48"]
    config += ["tokenizer.encoder_heads=2", "tokenizer.decoder_heads=2", "prior_heads=2"]
    config += ["tokenizer.encoder_layers=1", "tokenizer.decoder_layers=1", "prior_layers=1"]
    args = ["train", "--data", str(data), "--tasks", "reach,push", "--run", str(run), *TRAIN]
    for item in config:
        args += ["--policy-config", item]
    return args


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demos")
    write_synthetic_demos(folder, ["reach", "push"], demos=2, steps=40)
    return folder


def test_log_to_is_parsed_and_checked():
    assert parse_log_to("jsonl,tensorboard,wandb") == ("tensorboard", "wandb")
    assert parse_log_to("jsonl") == ()
    with pytest.raises(ValueError, match=r"unknown backend\(s\) \['mlflow'\]"):
        parse_log_to("tensorboard,mlflow")


def tensorboard_scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {
        tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }


def test_training_logs_to_tensorboard_and_an_offline_wandb_run(data, tmp_path, monkeypatch):
    from skillquest.cli import main

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    args = [*tiny_args(data, run), "--log-to", "jsonl,tensorboard,wandb"]
    assert main(args) == 0
    # JSONL always, with the throughput (the last step is always logged).
    rows = [json.loads(x) for x in (run / "tokenizer" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [4] and rows[0]["samples_per_s"] > 0
    # TensorBoard: one folder per stage, the logged rows under their names.
    scalars = tensorboard_scalars(run / "tensorboard" / "tokenizer")
    assert {"loss", "lr", "codebook_usage", "samples_per_s"} <= set(scalars)
    assert [step for step, _ in scalars["loss"]] == [4]
    assert scalars["loss"][0][1] == pytest.approx(rows[0]["loss"], rel=1e-5)
    assert "loss" in tensorboard_scalars(run / "tensorboard" / "prior")
    # W&B: an offline run in the run folder, its id kept for later sessions.
    run_id = (run / "wandb_id").read_text().strip()
    offline = list((run / "wandb").glob(f"offline-run-*-{run_id}"))
    assert len(offline) == 1 and list(offline[0].glob("*.wandb"))
    # A resumed session logs into the same W&B run.
    assert main([*args, "--resume"]) == 0
    assert (run / "wandb_id").read_text().strip() == run_id


def test_evaluations_are_logged_with_their_videos(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    info = {
        "per_task": [{"task": "reach", "task_id": 0, "pc_success": 80.0, "n_episodes": 5}],
        "overall": {"mean_task_pc_success": 80.0, "n_episodes": 5},
    }
    videos = tmp_path / "videos"
    videos.mkdir()
    import numpy as np
    from lerobot_fixture import IMAGE, _encode

    _encode(videos / "reach_0.mp4", [np.zeros((*IMAGE, 3), np.uint8)] * 4)
    with Tracker(tmp_path, ("tensorboard", "wandb"), {"run": {}}) as tracker:
        tracker.log_eval("5ep_seed1", info, videos)
    scalars = tensorboard_scalars(tmp_path / "tensorboard" / "eval")
    assert scalars["5ep_seed1/reach/pc_success"] == [(0, 80.0)]
    assert scalars["5ep_seed1/overall/mean_task_pc_success"] == [(0, 80.0)]
    offline = next((tmp_path / "wandb").glob("offline-run-*"))
    assert list((offline / "files" / "media" / "videos").rglob("*.mp4"))


def test_plot_overlays_runs_and_refuses_a_folder_that_is_no_run(data, tmp_path, capsys):
    from skillquest.cli import main

    runs = [tmp_path / "a", tmp_path / "b"]
    for run in runs:
        assert main(tiny_args(data, run)) == 0
    (runs[1] / "eval" / "x").mkdir(parents=True)
    info = {"per_task": [{"task": "reach", "pc_success": 60.0}], "overall": {}}
    (runs[1] / "eval" / "x" / "eval_info.json").write_text(json.dumps(info))
    (runs[1] / "eval" / "latest.json").write_text(json.dumps({"folder": "x"}))
    out = tmp_path / "plots"
    assert main(["plot", "--run", str(runs[0]), "--run", str(runs[1]), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == [
        "prior.png",
        "success.png",
        "tokenizer.png",
    ]
    assert all(p.stat().st_size > 5000 for p in out.glob("*.png"))
    from skillquest.analysis.curves import labels, read_metrics, read_success

    assert list(read_metrics(runs[0])) == ["tokenizer", "prior"]
    assert read_success(runs[1]) == {"reach": 60.0} and read_success(runs[0]) is None
    assert labels([tmp_path / "x" / "quest", tmp_path / "y" / "quest"])[0].endswith("x/quest")
    assert main(["plot", "--run", str(tmp_path)]) == 2
    assert "not a trained run folder" in capsys.readouterr().err


def test_push_uploads_the_policy_and_a_model_card_and_from_pretrained_reads_a_repo_id(
    data, tmp_path, monkeypatch
):
    from skillquest import hub
    from skillquest.cli import main
    from skillquest.policies import load_policy
    from skillquest.policies.quest import QuestPolicy

    run = tmp_path / "run"
    assert main(tiny_args(data, run)) == 0

    class FakeApi:
        def __init__(self):
            self.calls = []

        def create_repo(self, repo_id, **kwargs):
            self.calls.append(("create", repo_id, kwargs))

        def upload_folder(self, repo_id, folder_path, **kwargs):
            from pathlib import Path

            self.calls.append(
                ("upload", repo_id, sorted(p.name for p in Path(folder_path).iterdir()))
            )
            self.card = (Path(folder_path) / "README.md").read_text()

    api = FakeApi()
    assert hub.push(run, "me/quest-tiny", api=api) == "https://huggingface.co/me/quest-tiny"
    assert api.calls[0] == (
        "create",
        "me/quest-tiny",
        {"repo_type": "model", "private": False, "exist_ok": True},
    )
    assert api.calls[1][2] == ["README.md", "config.json", "model.safetensors", "run_config.json"]
    assert "library_name: skillquest" in api.card and 'load_policy("me/quest-tiny")' in api.card
    assert "| tokenizer | 4 | 8 |" in api.card and "reach, push" in api.card
    # The repo's files, as the Hub would serve them: a repo id resolves through the cache.
    local = tmp_path / "hub"
    assert (
        main(["push", "--run", str(run), "--repo-id", "me/quest-tiny", "--local-dir", str(local)])
        == 0
    )
    monkeypatch.setattr("huggingface_hub.snapshot_download", lambda repo_id, **kw: str(local))
    policy = load_policy("me/quest-tiny")
    assert isinstance(policy, QuestPolicy) and isinstance(
        QuestPolicy.from_pretrained("me/quest-tiny"), QuestPolicy
    )

    def offline(repo_id, **kw):
        raise OSError("no network")

    monkeypatch.setattr("huggingface_hub.snapshot_download", offline)
    with pytest.raises(FileNotFoundError, match=r"not a local folder, and the Hub repo me/x"):
        load_policy("me/x")
    with pytest.raises(FileNotFoundError, match=r"train the run to its end"):
        hub.hub_folder(tmp_path / "nothing", tmp_path / "out")


def test_help_starts_without_torch_in_under_a_second():
    code = (
        "import sys, time; t = time.perf_counter(); from skillquest.cli import main\n"
        "try: main(['--help'])\nexcept SystemExit: pass\n"
        "print(time.perf_counter() - t, 'torch' in sys.modules, file=sys.stderr)"
    )
    begun = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    wall = time.perf_counter() - begun
    seconds, torch_loaded = result.stderr.split()[-2:]
    assert torch_loaded == "False"  # the only way to stay fast: torch alone takes ~1 s here
    assert "reproduce" in result.stdout and wall < 5  # loose: shared, noisy machines
    assert float(seconds) < 1.0
