"""The paper's protocols: each value pinned to its source, and --protocol through the CLI."""

import json

import h5py
import pytest

from skillquest.envs import libero as lb
from skillquest.pipeline import latest_eval
from skillquest.protocols import PROTOCOLS, StagePlan, get_protocol

MULTITASK = ("metaworld-ml45", "metaworld-ml45-state", "libero-90", "libero-long")
FEW_SHOT = ("metaworld-ml45-5shot", "metaworld-ml45-state-5shot", "libero-long-5shot")


def test_every_paper_experiment_has_a_protocol():
    assert set(PROTOCOLS) == {*MULTITASK, *FEW_SHOT}
    with pytest.raises(ValueError, match="unknown protocol 'ml45'.*metaworld-ml45"):
        get_protocol("ml45")


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_shared_training_settings_are_the_authors(name):
    p = get_protocol(name)
    # config/algo/quest.yaml: lr 1e-4, weight_decay 1e-4; config/algo/base.yaml: AdamW,
    # CosineAnnealingLR eta_min 1e-5; config/train_base.yaml: grad_clip 100.
    assert (p.lr, p.weight_decay, p.min_lr, p.grad_clip, p.warmup_steps) == (
        1e-4,
        1e-4,
        1e-5,
        100.0,
        0,
    )
    # config/algo/base.yaml: aug: image (config/algo/aug/image.yaml) for every algorithm.
    assert p.augmentation
    assert p.preset == "paper" and p.image_size == 128  # config/task/*_base.yaml: 128x128
    assert set(p.training) == {"quest", "resnet_t", "act", "diffusion", "vqbet"}
    cameras = [k for k in p.obs_keys if k.endswith("_rgb")]
    assert bool(cameras) == ("state" not in name)  # only the CPU variants go without images
    assert p.sources, "every protocol cites where its values come from"


def test_metaworld_protocols():
    for name in ("metaworld-ml45", "metaworld-ml45-state"):
        p = get_protocol(name)
        assert p.suite == "metaworld" and p.tasks == "ml45" and p.report == "final"
        # config/task/metaworld_ml45_prise.yaml demos_per_env 100; metaworld_base.yaml
        # demo_noise 0.2; scripts/generate_metaworld_dataset.py keeps failed rollouts.
        assert (p.collect_demos, p.noise, p.successful_only, p.demos) == (100, 0.2, False, None)
        assert p.episodes == 50  # paper §4: 50 rollouts per MetaWorld task
        # config/train_autoencoder.yaml: batch 256, 200 epochs for MetaWorld (its comment);
        # config/train_prior.yaml: 100 epochs on MetaWorld for all algos; batch 128.
        assert p.stages("quest") == {"tokenizer": StagePlan(200, 256), "prior": StagePlan(100)}
        assert p.stages("act") == {"train": StagePlan(100)}
        assert p.stages("vqbet") == {"vq": StagePlan(200, 128), "gpt": StagePlan(100)}
    # config/task/metaworld_base.yaml: corner_rgb + robot_states (8-d); ours are corner4_rgb
    # (see tests/test_metaworld_cameras.py) and robot_state.
    assert get_protocol("metaworld-ml45").obs_keys == ("corner4_rgb", "robot_state")
    assert get_protocol("metaworld-ml45-state").obs_keys == ("obs_gt", "robot_state")
    assert "not the paper's" in get_protocol("metaworld-ml45-state").summary


@pytest.mark.parametrize("name", ["metaworld-ml45-5shot", "metaworld-ml45-state-5shot"])
def test_metaworld_few_shot_protocols(name):
    p = get_protocol(name)
    assert p.pretrained == name.removesuffix("-5shot") and p.tasks == "ml45-test"
    assert p.demos == 5  # config/task/metaworld_ml45_prise_fewshot.yaml: demos_per_env 5
    assert p.decoder_loss_weight == 0.0  # the authors' README: algo.l1_loss_scale=0
    # Paper appendix: 10 evenly spaced checkpoints, 50 initial states, the best reported;
    # 100 fine-tuning epochs for QueST, ResNet-T, VQ-BeT, 200 for ACT and Diffusion Policy.
    assert (p.num_checkpoints, p.report, p.episodes) == (10, "best_checkpoint", 50)
    assert p.stages("quest") == {"finetune": StagePlan(100)}
    assert p.stages("resnet_t") == {"train": StagePlan(100)}
    assert p.stages("act") == p.stages("diffusion") == {"train": StagePlan(200)}
    assert p.stages("vqbet") == {"gpt": StagePlan(100)}


def test_libero_protocols():
    for name in ("libero-90", "libero-long"):
        p = get_protocol(name)
        # config/task/libero_base.yaml: two cameras, joint_states, ee_pos, gripper_states.
        assert p.obs_keys == (
            "agentview_rgb",
            "eye_in_hand_rgb",
            "joint_states",
            "ee_pos",
            "gripper_states",
        )
        assert p.episodes == 40  # paper §4: 40 rollouts per LIBERO task
        # config/train_autoencoder.yaml (100 for LIBERO, batch 256); config/train_prior.yaml
        # (20 for QueST, 100 for other algos on LIBERO); scripts/dp/main.sh: n_epochs 200.
        assert p.stages("quest") == {"tokenizer": StagePlan(100, 256), "prior": StagePlan(20)}
        assert p.stages("resnet_t") == {"train": StagePlan(100)}
        assert p.stages("diffusion") == {"train": StagePlan(200)}
    assert get_protocol("libero-90").suite == "libero_90"
    assert get_protocol("libero-long").suite == "libero_10"
    p = get_protocol("libero-long-5shot")
    # quest/utils/libero_utils.py: np.linspace(0, 49, 5, dtype=int).
    assert p.demo_indices == (0, 12, 24, 36, 49) == lb.FEWSHOT_DEMOS
    assert p.decoder_loss_weight == 10.0  # the authors' README / scripts/quest/finetune.sh
    assert p.report == "final"  # paper appendix: LIBERO reports the final checkpoint
    assert p.pretrained == "libero-90" and p.episodes == 40


def test_cli_protocol_values_overrides_and_few_shot(tmp_path, capsys):
    from skillquest.cli import main

    data = tmp_path / "data"
    collect = ["collect", "metaworld", "--protocol", "metaworld-ml45-state", "--out", str(data)]
    assert main([*collect, "--tasks", "reach", "--demos", "3"]) == 0
    with h5py.File(data / "reach.hdf5") as f:
        attrs = f["data"].attrs
        assert not attrs["successful_only"] and attrs["noise"] == 0.2  # failed demos kept
        assert list(attrs["obs_keys"]) == ["obs_gt", "robot_state"]

    run = tmp_path / "pre"
    train = ["train", "--protocol", "metaworld-ml45-state", "--data", str(data), "--tasks"]
    assert main([*train, "reach", "--run", str(run), "--steps", "2", "--batch-size", "8"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["protocol"] == "metaworld-ml45-state" and config["preset"] == "paper"
    assert config["obs_keys"] == ["obs_gt", "robot_state"]
    assert config["overrides"] == {"tasks": "reach", "batch_size": "8", "steps": "2"}
    stage = config["stages"]["tokenizer"]
    assert (stage["lr"], stage["grad_clip"], stage["steps"], stage["epochs"]) == (
        1e-4,
        100.0,
        2,
        None,
    )

    few = tmp_path / "few"
    finetune = ["finetune", "--protocol", "metaworld-ml45-state-5shot", "--from", str(run)]
    finetune += ["--data", str(data), "--tasks", "reach", "--batch-size", "8"]
    assert main([*finetune, "--run", str(few), "--steps", "2", "--demos", "2"]) == 0
    config = json.loads((few / "config.json").read_text())
    assert config["decoder_loss_weight"] == 0.0 and config["num_demos"] == 2
    assert config["stages"]["finetune"]["num_checkpoints"] == 10
    policy = json.loads((few / "policy" / "config.json").read_text())
    assert policy["config"]["decoder_loss_weight"] == 0.0
    rows = (few / "finetune" / "metrics.jsonl").read_text().splitlines()
    assert "decoder_l1" not in json.loads(rows[-1])  # weight 0: no decoding in the step
    # The run's protocol decides the report: the best of the evenly spaced checkpoints.
    assert main(["eval", "--run", str(few), "--episodes", "1", "--envs-per-task", "1"]) == 0
    info = latest_eval(few)
    assert len(info["checkpoints"]) == 2 and info["best_checkpoint"] in info["checkpoints"]
    capsys.readouterr()

    # An explicit option wins over the protocol: decoder-loss weight 10, prior-only.
    again = tmp_path / "few10"
    args = [*finetune, "--run", str(again), "--steps", "1", "--demos", "2"]
    args += ["--decoder-loss-weight", "10", "--freeze-decoder"]
    assert main(args) == 0
    config = json.loads((again / "config.json").read_text())
    assert config["decoder_loss_weight"] == 10.0 and config["finetune_decoder"] is False
    assert config["overrides"]["decoder_loss_weight"] == 10.0
    assert "decoder_l1" in (again / "finetune" / "metrics.jsonl").read_text()


def test_cli_lists_protocols(capsys):
    from skillquest.cli import main

    assert main(["protocols"]) == 0
    assert "metaworld-ml45-state" in capsys.readouterr().out
    assert main(["protocols", "libero-long-5shot"]) == 0
    out = capsys.readouterr().out
    assert "demo_indices: (0, 12, 24, 36, 49)" in out and "libero_utils.py" in out
