import json

import pytest

from skillquest.experiments.ml45 import ML45, ML45Config


def test_budgets_and_few_shot_variants_follow_the_protocols(tmp_path):
    cpu = ML45(ML45Config(out=str(tmp_path), pretrain_steps=10_000, finetune_steps=500))
    assert len(cpu.train_tasks) == 45 and cpu.test_tasks[0] == "box-close"
    quest = cpu.pretrain_run("quest")
    assert {s: c.steps for s, c in quest.stages.items()} == {"tokenizer": 3000, "prior": 7000}
    assert cpu.pretrain_run("act").stages["train"].steps == 10_000  # equal gradient steps
    assert quest.stages["prior"].lr == 1e-3 and quest.obs_keys == ("obs_gt", "robot_state")
    few = cpu.fewshot_run("quest", seed=2)
    stage = few.stages["finetune"]
    assert (few.num_demos, stage.num_checkpoints, stage.seed, stage.steps) == (5, 10, 2, 500)
    assert few.decoder_loss_weight == 0.0 and few.finetune_from == str(tmp_path / "quest/pretrain")
    assert cpu.fewshot_run("quest", 0, "frozen-decoder").finetune_decoder is False
    assert cpu.fewshot_run("quest", 0, "decoder-loss-10").decoder_loss_weight == 10.0
    assert cpu.fewshot_run("act", 0).decoder_loss_weight is None
    assert cpu.variants("act") == ("default",) and len(cpu.variants("quest")) == 3
    assert cpu.dir("quest", 1, "decoder-loss-10").name == "fewshot-decoder-loss-10-seed1"
    assert cpu.dir("quest", 1).name == "fewshot-seed1"
    # One variant on its own: the other policies still run their default fine-tuning.
    only = ML45(ML45Config(out=str(tmp_path), variants=("decoder-loss-10",)))
    assert only.variants("quest") == ("decoder-loss-10",) and only.variants("act") == ("default",)
    paper = ML45(ML45Config(out=str(tmp_path), budget="paper", preset="paper"))
    stages = paper.pretrain_run("quest").stages
    assert (stages["tokenizer"].epochs, stages["tokenizer"].batch_size) == (200, 256)
    assert stages["prior"].lr == 1e-4 and stages["prior"].grad_clip == 100.0
    assert paper.fewshot_run("act", 0).stages["train"].epochs == 200


def test_bad_experiment_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown policies"):
        ML45Config(policies=("quest", "bc"))
    with pytest.raises(ValueError, match="not a MetaWorld multitask protocol"):
        ML45Config(protocol="libero-90")
    with pytest.raises(ValueError, match="budget must be"):
        ML45Config(budget="gpu")
    with pytest.raises(ValueError, match="no report to include"):
        ML45Config(include=(str(tmp_path / "report.json"),))
    with pytest.raises(ValueError, match="few-shot variants \\['decoder-loss-5'\\]"):
        ML45Config(variants=("default", "decoder-loss-5"))


def test_the_experiment_runs_end_to_end_and_a_rerun_skips_every_unit(tmp_path, capsys):
    config = ML45Config(
        out=str(tmp_path / "out"), data_dir=str(tmp_path / "data"), policies=("quest",),
        tasks="reach", heldout_tasks="drawer-close", demos=5, pretrain_steps=6,
        finetune_steps=3, seeds=(0, 1), variants=("default",), episodes=1, max_steps=10,
    )  # fmt: skip
    report = ML45(config).run()
    quest = report["results"]["quest"]
    assert set(quest["multitask"]["per_task"]) == {"reach"}
    assert set(quest["fewshot"]["seeds"]) == {0, 1} and quest["fewshot"]["se"] is not None
    assert len(quest["fewshot"]["seeds"][0]["checkpoints"]) == 3  # every checkpoint evaluated
    for name in ("report.md", "report.json", "ml45.png", "experiment.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    capsys.readouterr()
    again = ML45(config).run()
    log = capsys.readouterr().out
    assert log.count("complete, skipped") == 2 + 1 + 1 + 2 * 2  # collect 2, pretrain, eval, 5-shot
    assert json.loads(json.dumps(again["results"])) == json.loads(json.dumps(report["results"]))


def test_standard_error_over_seeds():
    from skillquest.experiments.ml45 import _mean_se

    result = _mean_se({0: {"mean": 60.0}, 1: {"mean": 70.0}, 2: {"mean": 80.0}})
    assert result == {"mean": 70.0, "se": round(10 / 3**0.5, 2)}  # std (n-1) / sqrt(n)
    assert _mean_se({0: {"mean": 55.0}}) == {"mean": 55.0, "se": None}


def _tiny(tmp_path, **fields) -> ML45Config:
    settings = dict(
        out=str(tmp_path / "out"), data_dir=str(tmp_path / "data"), policies=("quest",),
        tasks="reach", heldout_tasks="drawer-close", demos=5, pretrain_steps=6,
        finetune_steps=3, seeds=(0,), variants=("default",), episodes=1, max_steps=10,
    )  # fmt: skip
    return ML45Config(**{**settings, **fields})


def test_the_best_checkpoint_is_the_one_with_the_highest_mean(tmp_path):
    from skillquest import pipeline
    from skillquest.evaluate import write_report

    experiment = ML45(_tiny(tmp_path))
    experiment.collect()
    pre, few = experiment.dir("quest"), experiment.dir("quest", 0)
    pipeline.train(experiment.pretrain_run("quest"), pre)
    pipeline.finetune(experiment.fewshot_run("quest", 0), few)
    run = pipeline.load_run_config(few)
    folder = pipeline.eval_folder(few, run, experiment.eval, best_checkpoint=True)
    checkpoints = sorted((few / "finetune" / "checkpoints").iterdir())
    assert len(checkpoints) == 3
    for checkpoint, success in zip(checkpoints, (40.0, 90.0, 60.0), strict=True):
        info = {
            "per_task": [{"task": "drawer-close", "pc_success": success, "n_episodes": 1,
                          "metrics": {"successes": [], "episode_lengths": []}}],
            "overall": {"pc_success": success, "mean_task_pc_success": success, "n_episodes": 1},
        }  # fmt: skip
        write_report(info, folder / "checkpoints" / checkpoint.name)  # as if evaluated
    best = pipeline.evaluate_checkpoints(few, experiment.eval)
    assert best["best_checkpoint"] == checkpoints[1].name
    assert best["overall"]["mean_task_pc_success"] == 90.0
    assert list(best["checkpoints"].values()) == [40.0, 90.0, 60.0]


def test_a_unit_killed_mid_way_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    args = [
        sys.executable, "-m", "skillquest.cli", "reproduce", "ml45", "--policies", "quest",
        "--out", str(tmp_path / "out"), "--data", str(tmp_path / "data"), "--tasks", "reach",
        "--heldout-tasks", "drawer-close", "--demos", "5", "--pretrain-steps", "100",
        "--finetune-steps", "3", "--seeds", "0", "--variants", "default", "--episodes", "1",
        "--max-steps", "10",
    ]  # fmt: skip
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoints = tmp_path / "out" / "quest" / "pretrain" / "prior" / "checkpoints"
    deadline = time.time() + 400
    while not (checkpoints.exists() and any(checkpoints.glob("step_*"))):
        assert process.poll() is None and time.time() < deadline
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)  # in the pretraining unit, after a prior checkpoint
    process.wait()
    assert not (tmp_path / "out" / "quest" / "pretrain" / "policy").exists()
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "collect train tasks: complete, skipped" in done.stdout
    metrics = (tmp_path / "out" / "quest" / "pretrain" / "prior" / "metrics.jsonl").read_text()
    assert json.loads(metrics.splitlines()[-1])["step"] == 70  # 70 % of the 100 steps
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "fewshot" in report["results"]["quest"]


def test_the_wall_clock_table_sums_every_unit_once_all_seeds_are_done():
    from skillquest.experiments.ml45 import wall_clock_table

    seed = {"train_s": {"finetune": 100.0}, "checkpoints_eval_s": 600.0}
    results = {
        "quest": {
            "multitask": {"eval_s": 300.0},
            "train_s": {"tokenizer": 1000.0, "prior": 2000.0},
            "fewshot": {"seeds": {0: seed, 1: seed}},
        },
        "act": {
            "multitask": {"eval_s": 200.0},
            "train_s": {"train": 1200.0},
            "fewshot": {"seeds": {0: seed}},
        },
        "vqbet": {},  # not pretrained yet: no row
    }
    rows = [line for line in wall_clock_table(results, 2) if line.startswith("| ")][1:]
    assert len(rows) == 2
    assert rows[0] == (
        "| quest | 3000 (tokenizer 1000, prior 2000) | 300 | 100.0 | 600.0 | 4700 (1.31 h) |"
    )
    assert rows[1].endswith("| 100.0 | 600.0 | – |")  # one seed of two: no total yet


def test_the_papers_tables_cover_the_split_and_average_to_its_figure():
    from skillquest.envs.metaworld import ML45_TEST, task_set
    from skillquest.experiments import paper_ml45

    assert sorted(paper_ml45.MULTITASK) == sorted(task_set("ml45"))
    assert sorted(paper_ml45.FEWSHOT) == sorted(ML45_TEST)
    # Figure 3's bars as issue 13 quotes them; ResNet-T's 5-shot is only in the table.
    assert paper_ml45.means() == {
        "quest": (91.7, 71.9), "act": (91.7, 70.8), "diffusion": (90.0, 66.1),
        "resnet_t": (88.2, 54.0), "vqbet": (86.1, 68.7), "prise": (None, 66.8),
    }  # fmt: skip
    assert paper_ml45.FEWSHOT["disassemble"]["quest"] == (76.4, 26.0)


def test_the_report_sets_our_figures_beside_the_papers_per_task_and_per_variant():
    from dataclasses import asdict

    from skillquest.experiments import paper_ml45
    from skillquest.experiments.ml45 import PAPER_ML45, report_markdown

    def seeds(value):
        seed = {"mean": value, "per_task": {"box-close": value}, "train_s": {}}
        return {0: {**seed, "checkpoints_eval_s": 1.0}}

    quest = {
        "multitask": {"mean": 80.0, "per_task": {"assembly": 32.0}, "eval_s": 1.0},
        "train_s": {"tokenizer": 1.0, "prior": 1.0},
        "fewshot": {"seeds": seeds(60.0), "mean": 60.0, "se": None},
        "fewshot-frozen-decoder": {"seeds": seeds(55.0), "mean": 55.0, "se": None},
    }
    text = report_markdown({
        "experiment": asdict(ML45Config(out="x")), "protocol": "metaworld-ml45-state",
        "eval": {"episodes": 50, "seed": 1}, "paper": PAPER_ML45,
        "paper_per_task": {"multitask": paper_ml45.MULTITASK, "fewshot": paper_ml45.FEWSHOT},
        "authors_code_reproduction": {"quest": (84.3, 39.0)}, "results": {"quest": quest},
    })  # fmt: skip
    assert "| quest | 80.0 | 91.7 | 60.0 | 71.9 |" in text
    assert "| assembly | 32.0 | 100.0 |" in text  # the paper's QueST on assembly
    assert "| box-close | 60 | 84.0 ± 7.3 |" in text
    assert "| the protocol's | 1 | 60.0 |" in text
    assert "| finetune_decoder = False | 1 | 55.0 |" in text


def test_an_earlier_reports_units_fill_what_the_run_folder_lacks(tmp_path):
    def unit(mean):
        return {"mean": mean, "per_task": {}, "train_s": {}, "checkpoints_eval_s": 1.0}

    earlier = {
        "diffusion": {
            "multitask": {"mean": 80.0, "per_task": {}, "eval_s": 1.0},
            "train_s": {"train": 2.0},
            "fewshot": {"seeds": {"0": unit(64.0), "1": unit(62.0), "2": unit(10.0)}},
        },
        "act": {"fewshot": {"seeds": {"5": unit(70.0)}}},  # a seed this experiment lacks
    }
    path = tmp_path / "earlier.json"
    path.write_text(json.dumps({"results": earlier}))
    experiment = ML45(ML45Config(out=str(tmp_path), policies=("act", "diffusion"),
                                 include=(str(path),)))  # fmt: skip
    here = {"act": {}, "diffusion": {"fewshot": {"seeds": {2: unit(66.0)}}}}
    merged, taken = experiment.included_results(here)
    diffusion = merged["diffusion"]
    assert [s["mean"] for s in diffusion["fewshot"]["seeds"].values()] == [64.0, 62.0, 66.0]
    assert (diffusion["fewshot"]["mean"], diffusion["fewshot"]["se"]) == (64.0, 1.15)
    assert diffusion["multitask"]["mean"] == 80.0 and diffusion["train_s"] == {"train": 2.0}
    assert merged["act"] == {}
    assert taken == [f"diffusion: multitask; 5-shot seeds 0, 1 ({path})"]
    assert here["diffusion"]["fewshot"]["seeds"].keys() == {2}  # the run folder's left as it was
