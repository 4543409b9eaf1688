"""Nothing silent: checked options, seeded initialization, named files in errors, file modes."""

import os
import stat

import pytest
import torch
from conftest import write_synthetic_demos

from skillquest import pipeline
from skillquest.serialization import atomic_write_text
from skillquest.train import TrainConfig


@pytest.fixture
def synthetic_demos(tmp_path):
    write_synthetic_demos(tmp_path, ("reach", "door-open"))
    return tmp_path


@pytest.mark.parametrize(
    "option, value",
    [
        ("--steps", "0"),
        ("--steps", "tokenizer=2,prior=-1"),
        ("--epochs", "0"),
        ("--batch-size", "0"),
        ("--batch-size", "-4"),
        ("--lr", "0"),
        ("--demos", "0"),
        ("--checkpoint-every", "0"),
    ],
)
def test_bad_numbers_are_refused_at_parse_time_naming_the_option(option, value, tmp_path, capsys):
    from skillquest.cli import main

    run = tmp_path / "run"
    args = ["train", "--data", str(tmp_path), "--tasks", "reach", "--run", str(run)]
    if option != "--steps":
        args += ["--steps", "2"]
    with pytest.raises(SystemExit) as exit_:
        main([*args, option, value])
    assert exit_.value.code == 2
    assert option in capsys.readouterr().err
    assert not run.exists()  # nothing written that blocks the corrected command


@pytest.mark.parametrize(
    "args",
    [
        ["eval", "--run", "r", "--episodes", "0"],
        ["eval", "--run", "r", "--envs-per-task", "0"],
        ["collect", "metaworld", "--demos", "0"],
        ["collect", "metaworld", "--demos", "-3"],
        ["collect", "metaworld", "--workers", "0"],
    ],
)
def test_bad_counts_of_eval_and_collect_are_refused(args, capsys):
    from skillquest.cli import main

    with pytest.raises(SystemExit):
        main(args)
    assert args[-2] in capsys.readouterr().err


def _train(data, run_dir, seed):
    stage = TrainConfig(steps=2, batch_size=8, seed=seed, log_every=1)
    run = pipeline.RunConfig(
        data_dir=str(data),
        tasks=("reach", "door-open"),
        stages={"tokenizer": stage, "prior": stage},
    )
    return pipeline.train(run, run_dir).state_dict()


def test_the_seed_decides_the_initial_weights_and_so_the_trained_ones(synthetic_demos, tmp_path):
    torch.manual_seed(123)  # whatever the global state before: the run's seed decides
    a = _train(synthetic_demos, tmp_path / "a", seed=5)
    torch.manual_seed(456)
    b = _train(synthetic_demos, tmp_path / "b", seed=5)
    c = _train(synthetic_demos, tmp_path / "c", seed=6)
    for name, value in a.items():
        assert torch.equal(value, b[name]), name
    assert any(not torch.equal(value, c[name]) for name, value in a.items())


def test_a_broken_run_config_names_its_file_and_field(tmp_path):
    (tmp_path / "config.json").write_text('{"data_dir": "d", "tasks": ')
    with pytest.raises(ValueError, match=r"config.json is not valid JSON"):
        pipeline.load_run_config(tmp_path)
    (tmp_path / "config.json").write_text('{"data_dir": "d", "tasks": "reach"}')
    with pytest.raises(ValueError, match=r"config.json: RunConfig.tasks: expected a list"):
        pipeline.load_run_config(tmp_path)


def test_resume_compares_folders_not_spellings_and_shows_what_changed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    run = pipeline.RunConfig(data_dir="./data/", tasks=("reach",))
    pipeline.start_run(run, tmp_path / "run", resume=False)
    pipeline.start_run(
        pipeline.RunConfig(data_dir="data", tasks=("reach",)), tmp_path / "run", True
    )
    other = pipeline.RunConfig(data_dir="data", tasks=("reach",), preset="paper")
    with pytest.raises(ValueError, match=r"preset: 'small' -> 'paper'"):
        pipeline.start_run(other, tmp_path / "run", resume=True)


def test_files_are_written_with_the_process_umask(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        from conftest import tiny_policy

        tiny_policy().save_pretrained(tmp_path / "policy")
    finally:
        os.umask(old)
    for path in (tmp_path / "a.json", tmp_path / "policy" / "model.safetensors"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path


def test_demo_keeps_the_users_thread_count(monkeypatch, tmp_path):
    monkeypatch.setattr(pipeline, "collect", lambda config: [])
    monkeypatch.setattr(pipeline, "train", lambda run, out, resume: None)
    monkeypatch.setattr(pipeline, "evaluate_run", lambda out, config: {})
    torch.set_num_threads(1)
    try:
        pipeline.demo(tmp_path / "out", tmp_path / "data")
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(2)
