"""Collection, dataset windows, trainer resume and evaluation on tiny MetaWorld data."""

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from conftest import TINY_PRIOR, TINY_TOKENIZER

from skillquest.data.collect import CollectConfig, collect
from skillquest.data.dataset import DemoDataset
from skillquest.envs import metaworld as mw
from skillquest.evaluate import EvalConfig, evaluate_metaworld, results_table
from skillquest.pipeline import latest_eval, task_ids
from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.train import TrainConfig, Trainer, batch_indices, complete_checkpoints

TASKS = ("reach", "button-press-topdown")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    config = CollectConfig(tasks=TASKS, out_dir=str(out), num_demos=3, seed=0, workers=2)
    return out, collect(config)


def test_collect_writes_the_documented_layout(demos):
    _, files = demos
    assert [f.name for f in files] == ["reach.hdf5", "button-press-topdown.hdf5"]
    with h5py.File(files[0]) as f:
        data = f["data"]
        assert data.attrs["task"] == "reach" and data.attrs["env_name"] == "reach-v3"
        assert data.attrs["complete"] and data.attrs["noise"] == 0.2 and data.attrs["seed"] == 0
        assert sorted(data) == ["demo_0", "demo_1", "demo_2"]
        demo = data["demo_0"]
        n = demo.attrs["num_samples"]
        assert demo["actions"].shape == (n, 4)
        assert demo["obs/obs_gt"].shape == (n, 39) and demo["obs/robot_state"].shape == (n, 8)
        assert demo["rewards"].shape == demo["dones"].shape == demo["success"].shape == (n,)
        assert demo["dones"][-1] and not demo["dones"][:-1].any()
        assert demo["success"][-1]  # successful episodes only, ending at the first success
        assert np.abs(demo["actions"][:]).max() <= 1.0
        assert demo.attrs["layout"].shape[0] >= 3
        np.testing.assert_array_equal(demo["obs/robot_state"][:, :4], demo["obs/obs_gt"][:, :4])


def test_collect_is_reproducible_and_resumable(demos, tmp_path):
    _, files = demos
    again = collect(CollectConfig(tasks=("reach",), out_dir=str(tmp_path), num_demos=3, workers=1))
    with h5py.File(files[0]) as a, h5py.File(again[0]) as b:
        for name in ("actions", "obs/obs_gt"):
            np.testing.assert_array_equal(a[f"data/demo_2/{name}"][:], b[f"data/demo_2/{name}"][:])
    # A complete file is kept as is; a partial one is redone.
    mtime = again[0].stat().st_mtime_ns
    (tmp_path / "button-press-topdown.hdf5.partial").write_bytes(b"half a file")
    collect(CollectConfig(tasks=TASKS, out_dir=str(tmp_path), num_demos=3, workers=1))
    assert again[0].stat().st_mtime_ns == mtime
    assert (tmp_path / "button-press-topdown.hdf5").exists()
    assert not (tmp_path / "button-press-topdown.hdf5.partial").exists()
    with pytest.raises(FileExistsError, match="other settings"):
        collect(CollectConfig(tasks=("reach",), out_dir=str(tmp_path), num_demos=4, workers=1))


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="unknown MetaWorld task.*pick-plaice"):
        mw.task_set("reach,pick-plaice")
    assert len(mw.task_set("ml45")) == 45 and len(mw.task_set("mt50")) == 50
    assert set(mw.task_set("ml45-test")) == set(mw.ML45_TEST)
    assert not set(mw.task_set("ml45")) & set(mw.ML45_TEST)


def test_windows_padding_and_masks(demos):
    _, files = demos
    ds = DemoDataset(files, ("obs_gt",), task_ids(), sequence_length=32, obs_history=2)
    with h5py.File(files[0]) as f:
        actions = f["data/demo_0/actions"][:]
        states = f["data/demo_0/obs/obs_gt"][:]
    n = len(actions)
    assert ds.task_id[0] == task_ids()["reach"]
    # First step: the observation history repeats the first observation.
    b = ds.batch(torch.tensor([0, 1, n - 1]))
    np.testing.assert_array_equal(b["obs"]["obs_gt"][0, 0], states[0])
    np.testing.assert_array_equal(b["obs"]["obs_gt"][0, 1], states[0])
    np.testing.assert_array_equal(b["obs"]["obs_gt"][1, 0], states[0])
    np.testing.assert_array_equal(b["obs"]["obs_gt"][1, 1], states[1])
    np.testing.assert_array_equal(b["actions"][1], actions[1:33])
    assert not b["action_is_pad"][1].any()
    # Last step: one real action, then the last action repeated and flagged as padding.
    np.testing.assert_array_equal(b["actions"][2], np.repeat(actions[-1:], 32, 0))
    assert not b["action_is_pad"][2, 0] and b["action_is_pad"][2, 1:].all()
    # The next episode's first window does not see this episode.
    nxt = ds.batch(torch.tensor([n]))
    with h5py.File(files[0]) as f:
        np.testing.assert_array_equal(nxt["obs"]["obs_gt"][0, 0], f["data/demo_1/obs/obs_gt"][0])
    few = DemoDataset(files, ("obs_gt",), task_ids(), num_demos=1)
    assert few.num_episodes == 2
    stats = ds.obs_stats()["obs_gt"]
    assert stats["mean"].shape == (39,) and (stats["std"] >= 0).all()


def test_bad_files_give_clear_errors(demos, tmp_path):
    _, files = demos
    ids = task_ids()
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        DemoDataset([tmp_path / "missing.hdf5"], ("obs_gt",), ids)
    corrupt = tmp_path / "corrupt.hdf5"
    corrupt.write_bytes(files[0].read_bytes()[:2000])
    with pytest.raises(ValueError, match="corrupt.hdf5"):
        DemoDataset([corrupt], ("obs_gt",), ids)
    with pytest.raises(KeyError, match="no 'camera'"):
        DemoDataset(files, ("camera",), ids)
    odd = tmp_path / "odd.hdf5"
    with h5py.File(odd, "w") as f:
        f["data/demo_0/actions"] = np.zeros((10, 7), np.float32)
        f["data/demo_0/obs/obs_gt"] = np.zeros((10, 39), np.float32)
        f["data"].attrs["task"] = "reach"
    with pytest.raises(ValueError, match="odd.hdf5: actions are 7-d"):
        DemoDataset([files[0], odd], ("obs_gt",), ids)
    with pytest.raises(ValueError, match="fewer than the 5"):
        DemoDataset(files, ("obs_gt",), ids, num_demos=5)


def small_policy(dataset: DemoDataset) -> QuestPolicy:
    config = quest_config(
        "paper",
        4,
        dataset.obs_shapes,
        num_tasks=len(task_ids()),
        tokenizer=TINY_TOKENIZER,
        **TINY_PRIOR,
    )
    policy = QuestPolicy(config)
    policy.set_obs_stats(dataset.obs_stats())
    return policy


def test_batches_are_a_function_of_the_step():
    a = batch_indices(100, 16, seed=3, step=9)
    assert torch.equal(a, batch_indices(100, 16, seed=3, step=9))
    assert not torch.equal(a, batch_indices(100, 16, seed=3, step=10))
    epoch = torch.cat([batch_indices(100, 20, 0, s) for s in range(5)])
    assert sorted(epoch.tolist()) == list(range(100))


def test_resumed_run_ends_with_the_same_weights(demos, tmp_path):
    _, files = demos
    ds = DemoDataset(files, ("obs_gt",), task_ids())
    config = TrainConfig(steps=6, batch_size=8, lr=1e-3, checkpoint_every=3, log_every=1)

    def fresh(stage):
        torch.manual_seed(0)
        policy = small_policy(ds)
        policy.set_stage(stage)
        return policy

    for stage in ("tokenizer", "finetune"):
        straight = Trainer(fresh(stage), ds, config, tmp_path / f"a-{stage}").run()

        class Killed(Exception):
            pass

        killed = Trainer(fresh(stage), ds, config, tmp_path / f"b-{stage}")
        original = killed.train_step

        def dies_at_step_5(batch, original=original, trainer=killed):
            if trainer.step == 4:
                raise Killed
            return original(batch)

        killed.train_step = dies_at_step_5
        with pytest.raises(Killed):
            killed.run()
        # What kills leave: a temporary folder, and a step folder emptied while pruning.
        checkpoints = tmp_path / f"b-{stage}" / "checkpoints"
        (checkpoints / ".tmp_abc").mkdir()
        (checkpoints / "step_0000005").mkdir()
        with pytest.raises(FileExistsError, match="resume"):
            Trainer(fresh(stage), ds, config, tmp_path / f"b-{stage}").run()
        torch.manual_seed(123)  # the resumed process starts from another RNG state
        resumed = Trainer(fresh(stage), ds, config, tmp_path / f"b-{stage}").run(resume=True)
        for (name, a), (_, b) in zip(
            straight.state_dict().items(), resumed.state_dict().items(), strict=True
        ):
            assert torch.equal(a, b), (stage, name)
        rows = [json.loads(x) for x in (tmp_path / f"a-{stage}" / "metrics.jsonl").open()]
        assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
        # The logged training time goes on from the checkpoint's, not from zero.
        b = tmp_path / f"b-{stage}"
        state = torch.load(b / "checkpoints" / "step_0000003" / "training_state.pt")
        rows = [json.loads(x) for x in (b / "metrics.jsonl").open()]
        assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]  # the rows past 3 superseded
        times = [r["time_s"] for r in rows]
        assert times == sorted(times) and times[3] >= round(state["elapsed_s"], 2) > 0
        assert not list(checkpoints.glob(".tmp_*"))
        assert [p.name for p in complete_checkpoints(checkpoints)] == [
            "step_0000003",
            "step_0000006",
        ]


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_and_micro_batches_train(precision, demos, tmp_path):
    _, files = demos
    ds = DemoDataset(files, ("obs_gt",), task_ids())
    policy = small_policy(ds)
    policy.set_stage("tokenizer")
    before = [p.detach().clone() for p in policy.parameters()]
    config = TrainConfig(
        steps=2, batch_size=8, log_every=1, mixed_precision=precision, gradient_accumulation=2
    )
    Trainer(policy, ds, config, tmp_path / precision).run()
    rows = [json.loads(x) for x in (tmp_path / precision / "metrics.jsonl").open()]
    assert all(np.isfinite(r["loss"]) for r in rows)
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
    assert all(p.dtype == torch.float32 for p in policy.parameters())  # weights stay fp32
    with pytest.raises(ValueError, match="split evenly"):
        Trainer(policy, ds, replace(config, batch_size=6, gradient_accumulation=4), tmp_path / "x")


def test_eval_returns_per_task_success_and_writes_eval_info(demos, tmp_path):
    _, files = demos
    ds = DemoDataset(files, ("obs_gt",), task_ids())
    policy = small_policy(ds)
    config = EvalConfig(episodes=3, seed=1, max_steps=40, envs_per_task=2)
    info = evaluate_metaworld(policy, TASKS, task_ids(), config, tmp_path / "eval")
    assert [t["task"] for t in info["per_task"]] == list(TASKS)
    for task in info["per_task"]:
        assert task["n_episodes"] == 3
        assert all(0 < n <= 40 for n in task["metrics"]["episode_lengths"])
    assert info["overall"]["n_episodes"] == 6
    assert 0 <= info["overall"]["policy_share"] <= 1
    saved = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert saved["overall"]["n_episodes"] == 6
    assert "| reach |" in (tmp_path / "eval" / "results.md").read_text()
    # The same seed gives the same episodes.
    again = evaluate_metaworld(policy, TASKS, task_ids(), config)
    assert [t["metrics"] for t in again["per_task"]] != [] and again["per_task"][0]["metrics"][
        "episode_lengths"
    ] == info["per_task"][0]["metrics"]["episode_lengths"]
    table = results_table([info, again])
    assert "±" in table and "mean over tasks" in table


def test_eval_keeps_at_most_max_envs_alive_and_runs_every_episode(demos):
    from skillquest.evaluate import MetaWorldEnvs, rollout

    _, files = demos
    policy = small_policy(DemoDataset(files, ("obs_gt",), task_ids()))
    alive, most = set(), [0]

    class Counted(MetaWorldEnvs):
        def make(self, task):
            env = super().make(task)
            alive.add(id(env))
            most[0] = max(most[0], len(alive))
            return env

        def close(self, env):
            alive.remove(id(env))
            super().close(env)

    config = EvalConfig(  # in this process, where the envs can be counted
        episodes=3, seed=1, max_steps=15, envs_per_task=2, max_envs=3, env_workers=0
    )
    info = rollout(policy, Counted(("obs_gt",)), TASKS, task_ids(), config)
    assert most[0] == 3 and not alive  # capped, and all closed at the end
    assert [t["n_episodes"] for t in info["per_task"]] == [3, 3]


def test_cli_train_finetune_eval(demos, tmp_path, capsys):
    from skillquest.cli import main

    data, _ = demos
    run = tmp_path / "run"
    common = ["--data", str(data), "--batch-size", "8", "--checkpoint-every", "2"]
    train = ["train", *common, "--tasks", "reach", "--run", str(run), "--steps"]
    assert main([*train, "tokenizer=2,prior=2"]) == 0
    assert (run / "policy" / "model.safetensors").exists()
    assert json.loads((run / "config.json").read_text())["tasks"] == ["reach"]
    # Run again without --resume: refused, with a message saying how to continue.
    assert main([*train, "2"]) == 2
    assert "resume" in capsys.readouterr().err
    # Resume only with the settings the run was started with.
    assert main([*train, "tokenizer=3,prior=2", "--resume"]) == 2
    assert "other settings (stages)" in capsys.readouterr().err
    assert json.loads((run / "config.json").read_text())["stages"]["tokenizer"]["steps"] == 2
    fewshot = tmp_path / "fewshot"
    args = ["finetune", "--from", str(run), *common, "--tasks", "button-press-topdown"]
    args += ["--run", str(fewshot), "--demos", "1", "--epochs", "1"]
    assert main([*args, "--num-checkpoints", "2"]) == 0
    assert (fewshot / "finetune" / "metrics.jsonl").exists()
    assert len(list((fewshot / "finetune" / "checkpoints").glob("step_*"))) == 2
    # --run-dir: the same option under the name torchrun lets through
    evaluate = ["eval", "--run-dir", str(fewshot), "--episodes", "1", "--envs-per-task", "1"]
    assert main(evaluate) == 0
    assert "button-press-topdown" in capsys.readouterr().out
    assert main([*evaluate, "--best-checkpoint"]) == 0
    info = latest_eval(fewshot)
    assert info["best_checkpoint"] in info["checkpoints"] and len(info["checkpoints"]) == 2
    # Every setting has its folder: nothing overwrites an earlier result.
    assert main([*evaluate, "--episodes", "2", "--policy-config", "execution_horizon=2"]) == 0
    folders = sorted(p.name for p in (fewshot / "eval").iterdir() if p.is_dir())
    assert folders == [
        "1ep_seed1_envs1x50g1_workers2",
        "1ep_seed1_envs1x50g1_workers2_best-checkpoint",
        "2ep_seed1_envs1x50g1_workers2_execution_horizon=2",
    ]
    assert latest_eval(fewshot)["overall"]["n_episodes"] == 2
    assert (
        json.loads((fewshot / "eval" / folders[0] / "eval_info.json").read_text())["overall"][
            "n_episodes"
        ]
        == 1
    )
    assert main([*evaluate, "--policy-config", "execution_horizon=99"]) == 2
    assert "execution_horizon must be in [1, 32]" in capsys.readouterr().err
    assert main([*evaluate, "--policy-config", "horizon=2"]) == 2
    assert "no field(s) ['horizon']" in capsys.readouterr().err
    assert main(["eval", "--run", str(tmp_path / "nothing")]) == 2
    bad = ["train", *common, "--tasks", "nope", "--run", str(tmp_path / "x")]
    assert main([*bad, "--steps", "1"]) == 2
    assert "unknown MetaWorld task" in capsys.readouterr().err
    other = ["train", *common, "--tasks", "reach", "--run", str(tmp_path / "y")]
    assert main([*other, "--steps", "tokenizer=1"]) == 2
    assert "'prior': give its length" in capsys.readouterr().err
    assert main([*other, "--steps", "decoder=1,prior=1"]) == 2
    assert "unknown stage 'decoder'" in capsys.readouterr().err


@pytest.mark.parametrize("policy", ["resnet_t", "act", "diffusion", "vqbet"])
def test_cli_trains_and_evaluates_a_baseline_without_special_cases(policy, demos, tmp_path, capsys):
    from skillquest.cli import main

    data, _ = demos
    run = tmp_path / policy
    train = ["train", "--policy", policy, "--data", str(data), "--tasks", "reach"]
    assert main([*train, "--run", str(run), "--steps", "3", "--batch-size", "8"]) == 0
    stages = {"vqbet": ("vq", "gpt")}.get(policy, ("train",))
    assert all((run / stage / "metrics.jsonl").exists() for stage in stages)
    assert main(["eval", "--run", str(run), "--episodes", "1", "--envs-per-task", "1"]) == 0
    assert "| reach |" in capsys.readouterr().out


def test_cli_compare_trains_evaluates_and_times_each_policy(demos, tmp_path, capsys):
    from skillquest.cli import main

    data, _ = demos
    out = tmp_path / "cmp"
    args = ["compare", "--policies", "quest,resnet_t", "--data", str(data), "--tasks", "reach"]
    args += ["--run", str(out), "--batch-size", "8", "--episodes", "1", "--envs-per-task", "1"]
    args += ["--latency-repeats", "2"]
    assert main([*args, "--steps", "tokenizer=2,prior=3,train=4"]) == 0
    summary = json.loads((out / "comparison.json").read_text())
    assert summary["runs"]["quest"]["steps"] == {"tokenizer": 2, "prior": 3}
    assert summary["runs"]["resnet_t"]["steps"] == {"train": 4}
    for r in summary["runs"].values():
        assert r["chunk_latency_ms_b1"] > 0 and set(r["per_task"]) == {"reach"}
    assert summary["runs"]["resnet_t"]["chunk_length"] == 1
    table = (out / "comparison.md").read_text()
    assert table.startswith("| task | quest | resnet_t |") and "chunk latency" in table
    assert "| reach |" in capsys.readouterr().out
    assert main([*args, "--steps", "2"]) == 2  # the runs exist: resume or a new folder
    assert "resume" in capsys.readouterr().err
    assert main([*args, "--resume", "--steps", "tokenizer=2,prior=3,train=4"]) == 0
    assert main([*args, "--policies", "quest,bc", "--steps", "1"]) == 2
    assert "unknown policies ['bc']" in capsys.readouterr().err
    assert main([*args, "--steps", "tokenizer=2,prior=3"]) == 2
    assert "'train': give its length" in capsys.readouterr().err


def test_comparison_table_refuses_runs_on_other_tasks():
    from skillquest.evaluate import comparison_table, eval_info

    ids = task_ids()
    a = eval_info({"reach": [(True, 10)]}, ids)
    b = eval_info({"door-open": [(False, 500)]}, ids)
    assert "| reach | 100.0 | 100.0 |" in comparison_table({"x": a, "y": a})
    with pytest.raises(ValueError, match="other tasks"):
        comparison_table({"x": a, "y": b})


def _tiny_prior_stage(files):
    config = quest_config(
        "paper", 4, {"obs_gt": (39,)}, num_tasks=50, tokenizer=TINY_TOKENIZER, **TINY_PRIOR
    )
    policy = QuestPolicy(config)
    dataset = DemoDataset(files, ("obs_gt",), task_ids(), sequence_length=32)
    policy.set_obs_stats(dataset.obs_stats())
    policy.set_stage("prior")
    return policy, dataset


def test_prior_targets_are_cached_once_and_rebuilt_when_the_tokenizer_changes(demos, tmp_path):
    _, files = demos
    policy, dataset = _tiny_prior_stage(files)
    trainer = Trainer(policy, dataset, TrainConfig(steps=1, batch_size=8), tmp_path / "prior")
    all_actions = dataset.batch(torch.arange(len(dataset)))["actions"]
    targets = trainer.frozen_targets(chunk=7)["target_tokens"]
    assert targets.shape == (len(dataset), 8)
    assert torch.equal(targets, policy.target_tokens(all_actions))
    cache = tmp_path / "prior" / "targets.safetensors"
    written = cache.stat().st_mtime_ns
    assert torch.equal(trainer.frozen_targets()["target_tokens"], targets)
    assert cache.stat().st_mtime_ns == written  # read back, not recomputed
    with torch.no_grad():
        policy.tokenizer.action_head.weight.add_(1.0)  # the decoder: still valid
    trainer.frozen_targets()
    assert cache.stat().st_mtime_ns == written
    with torch.no_grad():
        policy.tokenizer.action_proj.weight.mul_(-1.0)  # the encoder: other tokens
    rebuilt = trainer.frozen_targets()["target_tokens"]
    assert not torch.equal(rebuilt, targets)
    assert torch.equal(rebuilt, policy.target_tokens(all_actions))


def test_cached_prior_targets_train_the_same_weights_as_per_step_ones(demos, tmp_path):
    _, files = demos
    results = []
    for cached in (True, False):
        torch.manual_seed(0)
        policy, dataset = _tiny_prior_stage(files)
        if not cached:
            policy.frozen_targets_fingerprint = lambda: None
        config = TrainConfig(steps=3, batch_size=8, mixed_precision="no")
        Trainer(policy, dataset, config, tmp_path / str(cached)).run()
        results.append(policy.state_dict())
    assert (tmp_path / "True" / "targets.safetensors").exists()
    assert not (tmp_path / "False" / "targets.safetensors").exists()
    for name, value in results[0].items():
        torch.testing.assert_close(value, results[1][name], rtol=0, atol=0, msg=name)


def test_auto_precision_is_bf16_only_where_the_hardware_has_it(monkeypatch):
    import skillquest.train as train

    monkeypatch.setattr(train, "cpu_has_fast_bf16", lambda: True)
    assert train.resolve_precision("auto", "cpu") == "bf16"
    monkeypatch.setattr(train, "cpu_has_fast_bf16", lambda: False)
    assert train.resolve_precision("auto", "cpu") == "no"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert train.resolve_precision("auto", "cuda") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert train.resolve_precision("auto", "cuda") == "no"
    assert train.resolve_precision("no", "cuda") == "no"
    assert train.resolve_precision("fp16", "cpu") == "fp16"
    with pytest.raises(ValueError, match="mixed_precision must be auto"):
        train.resolve_precision("fp8", "cpu")


def test_the_resolved_precision_is_saved_with_the_stage(demos, tmp_path, monkeypatch):
    import skillquest.train as train

    monkeypatch.setattr(train, "cpu_has_fast_bf16", lambda: False)
    _, files = demos
    policy, dataset = _tiny_prior_stage(files)
    Trainer(policy, dataset, TrainConfig(steps=1, batch_size=4), tmp_path / "prior").run()
    saved = json.loads((tmp_path / "prior" / "train_config.json").read_text())
    assert saved["mixed_precision"] == "no"


@pytest.mark.parametrize("groups", [1, 2, 3])
def test_the_env_worker_gives_the_episodes_of_the_in_process_path(groups, demos):
    _, files = demos
    policy = small_policy(DemoDataset(files, ("obs_gt",), task_ids()))
    infos = []
    for workers in (0, 1):
        config = EvalConfig(
            episodes=5,
            seed=2,
            max_steps=40,
            envs_per_task=3,
            env_groups=groups,
            env_workers=workers,
        )
        infos.append(evaluate_metaworld(policy, TASKS, task_ids(), config))
    local, pooled = ([t["metrics"] for t in info["per_task"]] for info in infos)
    assert local == pooled and infos[0]["overall"]["env_steps"] == infos[1]["overall"]["env_steps"]
    assert all(len(m["successes"]) == 5 for m in local)


def test_shards_split_tasks_envs_and_groups():
    from skillquest.envs.episodes import Plan, shard

    plan = Plan(
        tasks=["a", "b", "c"], task_ids={}, episodes=5, envs_per_task=2, max_envs=50,
        groups=4, max_steps=10, obs_keys=("obs_gt",), history=1,
    )  # fmt: skip
    shares = shard(plan, 2)
    assert [s.tasks for s in shares] == [["a", "c"], ["b"]]
    assert [(s.max_envs, s.groups) for s in shares] == [(25, 2), (25, 2)]
    assert [s.tasks for s in shard(plan, 8)] == [["a"], ["b"], ["c"]]  # no empty share


def test_several_env_workers_run_every_episode_reproducibly(demos, tmp_path):
    from skillquest.pipeline import RunConfig, eval_folder

    _, files = demos
    policy = small_policy(DemoDataset(files, ("obs_gt",), task_ids()))
    config = EvalConfig(episodes=3, seed=2, max_steps=30, envs_per_task=2, env_workers=2)
    threads = torch.get_num_threads()
    first, second = (evaluate_metaworld(policy, TASKS, task_ids(), config) for _ in range(2))
    assert torch.get_num_threads() == threads  # the policy's threads are given back
    per_task = [t["metrics"] for t in first["per_task"]]
    assert [t["task"] for t in first["per_task"]] == list(TASKS)
    assert all(len(m["successes"]) == 3 for m in per_task)
    assert per_task == [t["metrics"] for t in second["per_task"]]
    lengths = sum(sum(m["episode_lengths"]) for m in per_task)
    assert first["overall"]["env_steps"] == lengths
    run = RunConfig(data_dir=str(tmp_path), tasks=TASKS)
    assert eval_folder(tmp_path, run, config).name == "3ep_seed2_max30steps_envs2x50g1_workers2"


def test_a_killed_env_worker_is_an_error_not_a_hang(demos):
    import os
    import signal

    from skillquest.envs import episodes

    _, files = demos
    policy = small_policy(DemoDataset(files, ("obs_gt",), task_ids()))
    workers = []
    original = episodes.WorkerRunner.__init__

    def remember(self, *args, **kwargs):
        original(self, *args, **kwargs)
        workers.append(self.process)

    calls = [0]
    select = policy.select_action

    def kill_after_some_steps(batch, active=None):
        calls[0] += 1
        if calls[0] == 5:
            os.kill(workers[0].pid, signal.SIGKILL)
        return select(batch, active)

    policy.select_action = kill_after_some_steps
    episodes.WorkerRunner.__init__ = remember
    try:
        config = EvalConfig(
            episodes=4, seed=2, max_steps=200, envs_per_task=2, env_groups=2, env_workers=1
        )
        with pytest.raises(RuntimeError, match=r"evaluation worker \(pid \d+\) died"):
            evaluate_metaworld(policy, TASKS, task_ids(), config)
    finally:
        episodes.WorkerRunner.__init__ = original
    assert not workers[0].is_alive()


def test_success_rates_are_exact_percentages():
    from skillquest.evaluate import eval_info

    episodes = [(True, 10)] * 29 + [(False, 500)] * 21  # 100 * 29/50 is 57.99999999999999
    info = eval_info({"reach": episodes, "door-open": [(True, 5)] * 3}, task_ids())
    assert info["per_task"][0]["pc_success"] == 58.0
    assert info["overall"]["mean_task_pc_success"] == 79.0
    assert info["overall"]["pc_success"] == round(100 * 32 / 53, 6)
