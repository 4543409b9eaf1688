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
    assert cpu.fewshot_run("quest", 0, "-frozen-decoder").finetune_decoder is False
    assert cpu.fewshot_run("quest", 0, "-decoder-loss-10").decoder_loss_weight == 10.0
    assert cpu.fewshot_run("act", 0).decoder_loss_weight is None
    assert cpu.variants("act") == ("",) and len(cpu.variants("quest")) == 3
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


def test_the_experiment_runs_end_to_end_and_a_rerun_skips_every_unit(tmp_path, capsys):
    config = ML45Config(
        out=str(tmp_path / "out"), data_dir=str(tmp_path / "data"), policies=("quest",),
        tasks="reach", heldout_tasks="drawer-close", demos=5, pretrain_steps=6,
        finetune_steps=3, seeds=(0, 1), ablations=False, episodes=1, max_steps=10,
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
