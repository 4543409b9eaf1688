"""Data-parallel training and evaluation: 2 processes on the CPU (gloo), launched by torchrun.

Training: both replicas end with identical weights, equal (within float tolerance) to one
process with the same global batch; only the main process logs and checkpoints.
Evaluation: the tasks are split across the processes and gathered into one eval_info.
"""

import json
import subprocess
import sys
import textwrap

import pytest
import safetensors.torch
import torch
from conftest import write_synthetic_demos

TASKS = ("reach", "door-open")

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import torch, safetensors.torch
    from skillquest.data.dataset import DemoDataset
    from skillquest.evaluate import EvalConfig, evaluate_metaworld
    from skillquest.pipeline import task_ids
    from skillquest.policies.quest import QuestPolicy, quest_config
    from skillquest.train import TrainConfig, Trainer, process_state

    out, files, accumulation = Path(sys.argv[1]), sys.argv[2].split(","), int(sys.argv[3])
    mode = sys.argv[4]  # straight | die (in the prior stage, at step 2) | resume
    state = process_state()
    torch.manual_seed(0)
    tokenizer = dict(encoder_dim=32, decoder_dim=32, encoder_heads=2, decoder_heads=2,
                     encoder_layers=1, decoder_layers=1, attn_dropout=0.0)
    policy = QuestPolicy(quest_config(
        "paper", 4, {"obs_gt": (39,)}, num_tasks=50, tokenizer=tokenizer, prior_dim=48,
        prior_layers=1, prior_heads=2, attn_dropout=0.0, embed_dropout=0.0,
        lowdim_embed_dim=16,
    ))
    ds = DemoDataset(files, ("obs_gt",), task_ids())
    policy.set_obs_stats(ds.obs_stats())
    for stage in ("tokenizer", "prior"):
        policy.set_stage(stage)
        if stage == "prior" and state.is_main_process:
            (out / stage).mkdir(parents=True, exist_ok=True)
            safetensors.torch.save_model(policy, str(out / stage / "initial.safetensors"))
        config = TrainConfig(steps=3, batch_size=8, lr=1e-3, log_every=1, checkpoint_every=1,
                             gradient_accumulation=accumulation, mixed_precision="no")
        trainer = Trainer(policy, ds, config, out / stage)
        if mode == "die" and stage == "prior":
            step = trainer.train_step
            def dies_at_step_2(batch, step=step):
                if trainer.step == 2:
                    raise SystemExit(3)
                return step(batch)
            trainer.train_step = dies_at_step_2
        trainer.run(resume=mode == "resume")
    safetensors.torch.save_model(policy, str(out / f"rank{state.process_index}.safetensors"))
    info = evaluate_metaworld(policy, ("reach", "door-open"), task_ids(),
                              EvalConfig(episodes=2, max_steps=5, envs_per_task=2), out / "eval")
    (out / f"tasks{state.process_index}.json").write_text(
        json.dumps([t["task"] for t in info["per_task"]]))
    """
)


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    """Synthetic demos in our layout (no simulator needed to train)."""
    return write_synthetic_demos(tmp_path_factory.mktemp("demos"), TASKS)


def launch(out, files, processes: int, accumulation: int = 1, mode: str = "straight") -> int:
    script = out.parent / "train_script.py"
    script.write_text(SCRIPT)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    command += [f"--nproc_per_node={processes}", str(script), str(out), ",".join(files)]
    command += [str(accumulation), mode]
    done = subprocess.run(command, check=mode != "die", timeout=600, capture_output=True)
    return done.returncode


@pytest.fixture(scope="module")
def runs(demo_files, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for name, processes, accumulation in (("two", 2, 1), ("one", 1, 1), ("accumulated", 1, 2)):
        launch(root / name, demo_files, processes, accumulation)
    assert launch(root / "killed", demo_files, 2, mode="die") != 0
    assert not (root / "killed" / "prior" / "checkpoints" / "step_0000003").exists()
    launch(root / "killed", demo_files, 2, mode="resume")
    return root


def test_two_processes_train_like_one_with_the_same_global_batch(runs):
    a = safetensors.torch.load_file(runs / "two" / "rank0.safetensors")
    b = safetensors.torch.load_file(runs / "two" / "rank1.safetensors")
    initial = safetensors.torch.load_file(runs / "two" / "prior" / "initial.safetensors")
    single = safetensors.torch.load_file(runs / "one" / "rank0.safetensors")
    accumulated = safetensors.torch.load_file(runs / "accumulated" / "rank0.safetensors")
    # Summation order differs, and Adam turns the rounding of gradients that are ~0 (the key
    # biases of attention) into steps of up to lr: 1e-4 after 6 steps of lr 1e-3.
    for name, value in a.items():
        assert torch.equal(value, b[name]), name  # the replicas are identical
        assert torch.allclose(value, single[name], atol=1e-4), name
        assert torch.allclose(accumulated[name], single[name], atol=1e-4), name
    assert any(not torch.equal(a[n], initial[n]) for n in a)  # training moved the weights
    # Only the main process logged and checkpointed: one row per step.
    rows = (runs / "two" / "prior" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3]
    assert len(list((runs / "two" / "prior" / "checkpoints").glob("step_*"))) == 2  # kept


def test_a_killed_two_process_run_resumes_to_the_same_weights(runs):
    straight = safetensors.torch.load_file(runs / "two" / "rank0.safetensors")
    for rank in (0, 1):
        resumed = safetensors.torch.load_file(runs / "killed" / f"rank{rank}.safetensors")
        for name, value in straight.items():
            assert torch.allclose(resumed[name], value, atol=1e-6), (rank, name)


def test_two_process_evaluation_gathers_every_task_once(runs):
    info = json.loads((runs / "two" / "eval" / "eval_info.json").read_text())
    assert [t["task"] for t in info["per_task"]] == list(TASKS)
    assert [t["n_episodes"] for t in info["per_task"]] == [2, 2]
    for rank in (0, 1):  # every process returns the whole gathered result
        assert json.loads((runs / "two" / f"tasks{rank}.json").read_text()) == list(TASKS)
