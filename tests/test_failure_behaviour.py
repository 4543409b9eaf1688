"""Nothing silent: checked options, seeded initialization, named files in errors, file modes."""

import json
import os
import signal
import stat
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import replace

import h5py
import numpy as np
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
    from skillquest.experiments import demo

    monkeypatch.setattr(demo, "collect", lambda config: [])
    monkeypatch.setattr(demo, "train", lambda run, out, resume: None)
    monkeypatch.setattr(demo, "evaluate_run", lambda out, config: {})
    torch.set_num_threads(1)
    try:
        demo.demo(tmp_path / "out", tmp_path / "data")
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(2)


def test_nan_in_observations_is_refused_at_load_naming_file_demo_key_and_step(tmp_path):
    from skillquest.data.dataset import DemoDataset
    from skillquest.pipeline import task_ids

    (path,) = write_synthetic_demos(tmp_path, ("reach",))
    with h5py.File(path, "a") as f:
        states = f["data/demo_1/obs/obs_gt"][:]
        states[17, 3] = np.nan
        f["data/demo_1/obs/obs_gt"][...] = states
    with pytest.raises(ValueError, match=r"reach.hdf5: data/demo_1/obs/obs_gt is not finite "):
        DemoDataset([path], ("obs_gt",), task_ids())
    with pytest.raises(ValueError, match="first at step 17"):
        DemoDataset([path], ("obs_gt",), task_ids())


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    from conftest import TINY_PRIOR, TINY_TOKENIZER

    from skillquest.data.dataset import DemoDataset
    from skillquest.pipeline import task_ids
    from skillquest.policies.quest import QuestPolicy, quest_config
    from skillquest.train import NonFiniteError, Trainer

    files = write_synthetic_demos(tmp_path, ("reach",))
    dataset = DemoDataset(files, ("obs_gt",), task_ids(), sequence_length=32)
    shapes = {"obs_gt": (39,)}
    config = quest_config("paper", 4, shapes, num_tasks=50, tokenizer=TINY_TOKENIZER, **TINY_PRIOR)
    policy = QuestPolicy(config)
    policy.set_obs_stats(dataset.obs_stats())
    trainer = Trainer(
        policy, dataset, TrainConfig(steps=6, batch_size=4, checkpoint_every=2), tmp_path / "t"
    )
    forward = policy.forward

    def poisoned(batch):
        loss, metrics = forward(batch)
        return (loss * float("nan") if trainer.step == 3 else loss), metrics

    policy.forward = poisoned
    with pytest.raises(NonFiniteError, match=r"at step 4; .*step_0000002"):
        trainer.run()
    good = tmp_path / "t" / "checkpoints" / "step_0000002" / "model.safetensors"
    import safetensors.torch

    weights = safetensors.torch.load_file(good)
    assert all(torch.isfinite(w).all() for w in weights.values())
    assert all(torch.isfinite(p).all() for p in policy.parameters())  # not stepped with NaN


@contextmanager
def holder(code: str, ready: str):
    """A separate Python process running `code` until it prints `ready`; killed at exit."""
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == ready
        yield process
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()


def test_a_run_folder_is_locked_while_a_run_works_in_it(tmp_path):
    run_dir = tmp_path / "run"
    code = f"""
import time
from pathlib import Path
from skillquest.pipeline import lock_run
lock_run(Path({str(run_dir)!r}))
print("locked", flush=True)
time.sleep(60)
"""
    run = pipeline.RunConfig(data_dir="d", tasks=("reach",))
    with holder(code, "locked") as process:
        with pytest.raises(FileExistsError, match=rf"in use by process {process.pid}"):
            pipeline.start_run(run, run_dir, resume=False)
        assert not (run_dir / "config.json").exists()
    pipeline.start_run(run, run_dir, resume=False)  # the dead holder's lock is taken over
    assert (run_dir / ".lock").read_text().strip() == str(os.getpid())


def _children(pid: int) -> set[int]:
    found = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            found |= {int(c) for c in f.read().split()}
    return found


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_killed_collect_leaves_no_orphan_workers(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "data"
    code = f"""
from skillquest.data.collect import CollectConfig, collect
collect(CollectConfig(tasks=("reach", "door-open"), out_dir={str(out)!r}, num_demos=200,
                      workers=2))
"""
    parent = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not list(out.glob("*.partial")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    workers = _children(parent.pid)
    assert len(workers) >= 2  # the pool at work
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)]
    # The folder is usable again at once: the partial files are redone.
    from skillquest.data.collect import CollectConfig, collect

    collect(CollectConfig(tasks=("reach",), out_dir=str(out), num_demos=1, workers=1))
    assert (out / "reach.hdf5").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--data", "nowhere"], "nowhere/reach.hdf5 does not exist"),
        (["--obs-keys", "obs_gt,robot_state"], "has no ['robot_state']"),
        (["--policy-config", "prior_dim=-"], "prior_dim"),
        (["--policy-config", "horizon=3"], "unknown config field(s) ['horizon']"),
    ],
)
def test_a_failed_start_writes_nothing_that_blocks_the_corrected_command(
    args, message, synthetic_demos, tmp_path, capsys
):
    from skillquest.cli import main

    run = tmp_path / "run"
    base = ["train", "--data", str(synthetic_demos), "--tasks", "reach", "--run", str(run)]
    base += ["--steps", "1", "--batch-size", "4"]
    assert main([*base, *args]) == 2
    assert message in capsys.readouterr().err
    assert not (run / "config.json").exists()
    assert main(base) == 0  # the corrected command just runs


def test_corrupt_weights_are_named_and_resume_falls_back_to_an_intact_checkpoint(
    synthetic_demos, tmp_path, capsys
):
    from skillquest.policies import load_policy

    run_dir = tmp_path / "run"
    _train(synthetic_demos, run_dir, seed=0)  # checkpoints at step 2 of each stage
    weights = run_dir / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"model.safetensors cannot be loaded"):
        load_policy(run_dir / "policy")

    from skillquest.data.dataset import DemoDataset
    from skillquest.pipeline import task_ids
    from skillquest.policies import make_policy
    from skillquest.train import Trainer

    dataset = DemoDataset([synthetic_demos / "reach.hdf5"], ("obs_gt",), task_ids())
    policy = make_policy("quest", "small", 4, {"obs_gt": (39,)}, num_tasks=50)
    config = TrainConfig(steps=4, batch_size=8, checkpoint_every=1, keep_checkpoints=3, log_every=1)
    Trainer(policy, dataset, config, tmp_path / "stage").run()
    newest = tmp_path / "stage" / "checkpoints" / "step_0000004" / "training_state.pt"
    newest.write_bytes(b"not a checkpoint")
    resumed = Trainer(policy, dataset, replace(config, steps=5), tmp_path / "stage")
    resumed.run(resume=True)
    assert "skipping a corrupt checkpoint" in capsys.readouterr().err
    rows = (tmp_path / "stage" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3, 4, 5]  # went on from step 3


def test_data_that_fails_to_load_leaves_no_run_behind(synthetic_demos, tmp_path, capsys):
    from skillquest.cli import main

    path = synthetic_demos / "reach.hdf5"
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/obs_gt"][5, 1] = np.inf
    run = tmp_path / "run"
    args = ["train", "--data", str(synthetic_demos), "--tasks", "reach", "--run", str(run)]
    args += ["--steps", "1", "--batch-size", "4"]
    assert main(args) == 2
    assert "obs/obs_gt is not finite (first at step 5)" in capsys.readouterr().err
    assert not (run / "config.json").exists()
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/obs_gt"][5, 1] = 0.0
    assert main(args) == 0


def test_configs_refuse_counts_that_make_no_sense():
    from skillquest.evaluate import EvalConfig

    with pytest.raises(ValueError, match="TrainConfig.batch_size must be at least 1, got 0"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="TrainConfig.steps must be at least 1"):
        TrainConfig(steps=0)
    TrainConfig(steps=0, epochs=2)  # epochs decide the length
    with pytest.raises(ValueError, match="EvalConfig.episodes must be at least 1, got 0"):
        EvalConfig(episodes=0)


def test_a_task_file_being_written_by_another_collect_is_a_clear_error(tmp_path):
    from skillquest.data.collect import CollectConfig, collect_task

    partial = tmp_path / "reach.hdf5.partial"
    code = f"""
import time, h5py
f = h5py.File({str(partial)!r}, "w")
print("open", flush=True)
time.sleep(60)
"""
    with holder(code, "open"):
        config = CollectConfig(tasks=("reach",), out_dir=str(tmp_path), num_demos=1)
        with pytest.raises(FileExistsError, match="being written by another process"):
            collect_task("reach", config)
