"""LeRobot datasets as training data: the v3.0 (and v2.1) reader, its windows against the
same demos stored as HDF5, action normalization, training and offline evaluation from the
CLI, and clear errors for broken datasets."""

import json
import shutil

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import TINY_PRIOR, TINY_TOKENIZER
from lerobot_fixture import CAMERA, TASKS, make_episodes, write_v21, write_v30

from skillquest.data.dataset import DemoDataset
from skillquest.data.lerobot import dataset_tasks, obs_key, read_lerobot
from skillquest.policies.quest import QuestPolicy, quest_config


@pytest.fixture(scope="module")
def episodes():
    return make_episodes()


@pytest.fixture(scope="module")
def v30(tmp_path_factory, episodes):
    return write_v30(tmp_path_factory.mktemp("lerobot") / "v30", episodes)


def read(root, tmp_path, **kwargs):
    return read_lerobot(root, image_size=None, cache_dir=tmp_path / "cache", **kwargs)


def test_v30_reads_every_episode_its_task_and_frames(v30, episodes, tmp_path):
    data = read(v30, tmp_path)
    assert data.episode_index == [0, 1, 2, 3]
    assert data.tasks == list(TASKS)
    assert dataset_tasks(v30) == list(TASKS)
    assert data.obs_shapes() == {"state": (6,), "images_front": (3, 24, 32)}
    for (task, actions, obs), (task0, actions0, state0, frames0) in zip(
        data.episodes, episodes, strict=True
    ):
        assert task == task0
        np.testing.assert_array_equal(actions, actions0)
        np.testing.assert_array_equal(obs["state"], state0)
        # Episodes share an mp4: each gets exactly its own frames (lossy codec, small error).
        error = np.abs(obs["images_front"].astype(int) - frames0.transpose(0, 3, 1, 2))
        assert obs["images_front"].dtype == np.uint8 and error.mean() < 4
    low, high = data.action_range()  # from meta/stats.json
    all_actions = np.concatenate([e[1] for e in episodes])
    np.testing.assert_allclose(low, all_actions.min(0), rtol=1e-6)
    np.testing.assert_allclose(high, all_actions.max(0), rtol=1e-6)
    assert obs_key("observation.images.front") == "images_front"


def test_v21_gives_the_same_episodes(tmp_path, episodes, v30):
    v21 = read(write_v21(tmp_path / "v21", episodes), tmp_path)
    ref = read(v30, tmp_path)
    for a, b in zip(v21.episodes, ref.episodes, strict=True):
        assert a[0] == b[0]
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2]["state"], b[2]["state"])
        assert a[2]["images_front"].shape == b[2]["images_front"].shape


def test_frames_are_resized_and_decoded_once(v30, tmp_path, monkeypatch):
    data = read_lerobot(v30, image_size=16, cache_dir=tmp_path / "cache")
    assert data.obs_shapes()["images_front"] == (3, 16, 16)
    import av

    def no_decoding(*args, **kwargs):
        raise AssertionError("decoded again although cached")

    monkeypatch.setattr(av, "open", no_decoding)
    again = read_lerobot(v30, image_size=16, cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(
        again.episodes[1][2]["images_front"], data.episodes[1][2]["images_front"]
    )


def write_hdf5(folder, episodes):
    """The same demos in our HDF5 layout, one file per task."""
    files = []
    for task in TASKS:
        path = folder / f"{task.replace(' ', '_')}.hdf5"
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            data.attrs["task"] = task
            mine = [e for e in episodes if e[0] == task]
            for i, (_, actions, state, _) in enumerate(mine):
                data[f"demo_{i}/actions"] = actions
                data[f"demo_{i}/obs/state"] = state
        files.append(path)
    return files


def test_windows_and_padding_equal_those_of_the_same_demos_in_hdf5(v30, episodes, tmp_path):
    ids = {t: i for i, t in enumerate(TASKS)}
    data = read(v30, tmp_path, obs_features=["observation.state"])
    # Our HDF5 files hold one task each: order the LeRobot episodes the same way.
    by_task = sorted(data.episodes, key=lambda e: TASKS.index(e[0]))
    ours = DemoDataset.from_episodes(by_task, ["state"], ids, sequence_length=32, obs_history=2)
    hdf5 = DemoDataset(write_hdf5(tmp_path, episodes), ["state"], ids, 32, obs_history=2)
    assert len(ours) == len(hdf5) == sum(len(e[1]) for e in episodes)
    index = torch.arange(len(ours))
    a, b = ours.batch(index), hdf5.batch(index)
    for key in ("actions", "action_is_pad", "task_id"):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(a["obs"]["state"], b["obs"]["state"])
    assert a["action_is_pad"].any()  # windows past an episode's end are padded


def tiny_quest(action_dim=3):
    config = quest_config(
        "paper",
        action_dim=action_dim,
        obs_shapes={"state": (6,)},
        tokenizer=TINY_TOKENIZER,
        num_tasks=2,
        **TINY_PRIOR,
    )
    return QuestPolicy(config)


def test_action_normalization_round_trips_and_is_saved(tmp_path):
    policy = tiny_quest()
    actions = torch.tensor([[0.9, 0.9, 0.0], [2.1, 1.5, 80.0], [1.5, 2.1, 40.0]])
    assert torch.equal(policy.normalize_actions(actions), actions)  # no range: unchanged
    policy.set_action_range(actions.amin(0).tolist(), actions.amax(0).tolist())
    scaled = policy.normalize_actions(actions)
    assert scaled.min() >= -1 - 1e-6 and scaled.max() <= 1 + 1e-6
    torch.testing.assert_close(scaled[:2], torch.tensor([[-1.0, -1.0, -1.0], [1.0, 0.0, 1.0]]))
    torch.testing.assert_close(policy.unnormalize_actions(scaled), actions)
    loaded = QuestPolicy.from_pretrained(policy.save_pretrained(tmp_path / "p")).eval()
    np.testing.assert_allclose(loaded.config.action_max, (2.1, 2.1, 80.0), rtol=1e-6)
    # Chunks come out in the data's units: the decoder's [-1, 1] mapped to the range.
    batch = {"obs": {"state": torch.randn(2, 1, 6)}, "task_id": torch.tensor([0, 1])}
    torch.manual_seed(0)
    raw = loaded.predict_chunk(batch)
    torch.manual_seed(0)
    chunk = loaded.predict_action_chunk(batch)
    torch.testing.assert_close(chunk, loaded.unnormalize_actions(raw))
    loaded.reset()
    torch.manual_seed(0)
    assert torch.allclose(loaded.select_action(batch), chunk[:, 0])


def test_cli_trains_on_a_lerobot_folder_and_evaluates_offline(v30, tmp_path, capsys, monkeypatch):
    from skillquest.cli import main

    monkeypatch.setenv("HOME", str(tmp_path))  # the frame cache
    run = tmp_path / "run"
    args = ["train", "--data-format", "lerobot", "--data", str(v30), "--text-encoder", "hash"]
    args += ["--run", str(run), "--steps", "3", "--batch-size", "8", "--image-size", "16"]
    assert main(args) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["tasks"] == list(TASKS) and config["data_format"] == "lerobot"
    assert config["obs_keys"] == ["observation.state", CAMERA]
    saved = json.loads((run / "policy" / "config.json").read_text())["config"]
    assert saved["action_max"][2] > 70  # the gripper's range, from meta/stats.json
    assert main(["eval", "--run", str(run), "--windows", "8"]) == 0
    out = capsys.readouterr().out
    assert "L1 executed actions" in out and TASKS[0] in out
    info = json.loads((run / "eval" / "offline8w_seed1" / "eval_info.json").read_text())
    assert info["mode"] == "offline" and info["overall"]["windows"] == 16
    assert all(t["l1_executed"] > 0 for t in info["per_task"])
    # One task (by its index), two demos: the few-shot selection.
    few = ["train", "--data-format", "lerobot", "--data", str(v30), "--text-encoder", "hash"]
    few += ["--run", str(tmp_path / "few"), "--steps", "1", "--batch-size", "8", "--tasks", "1"]
    few += ["--obs-keys", "observation.state", "--demos", "2"]
    assert main(few) == 0
    assert json.loads((tmp_path / "few" / "config.json").read_text())["tasks"] == [TASKS[1]]
    assert main([*few[:-2], "--demos", "3", "--run", str(tmp_path / "few3")]) == 2
    assert "fewer than 3 episodes" in capsys.readouterr().err


def broken(v30, tmp_path, name):
    root = tmp_path / name
    shutil.copytree(v30, root)
    return root


def test_broken_datasets_are_clear_errors(v30, tmp_path):
    missing = broken(v30, tmp_path, "missing")
    (missing / "meta" / "info.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"meta/info.json not found"):
        read(missing, tmp_path)

    no_shape = broken(v30, tmp_path, "no_shape")
    info = json.loads((no_shape / "meta" / "info.json").read_text())
    del info["features"]["observation.state"]["shape"]
    (no_shape / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"feature 'observation.state' has no 'shape'"):
        read(no_shape, tmp_path)

    gaps = broken(v30, tmp_path, "gaps")
    path = gaps / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = [r for r in pq.read_table(path).to_pylist() if r["episode_index"] != 1]
    pq.write_table(pa.Table.from_pylist(rows), path)
    with pytest.raises(ValueError, match=r"episode index gaps.*\[1\] missing"):
        read(gaps, tmp_path)

    short = broken(v30, tmp_path, "short")
    path = short / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[3]["length"] += 5  # the table says more frames than the video has...
    rows[3]["dataset_to_index"] += 5
    pq.write_table(pa.Table.from_pylist(rows), path)
    data = short / "data" / "chunk-000" / "file-001.parquet"
    table = pq.read_table(data).to_pylist()
    last = table[-1]
    table += [{**last, "frame_index": last["frame_index"] + k + 1} for k in range(5)]
    pq.write_table(pa.Table.from_pylist(table, schema=pq.read_schema(data)), data)
    with pytest.raises(
        ValueError, match=r"episode 3 has 52 video frames.*57 rows: the video is shorter"
    ):
        read(short, tmp_path)

    with pytest.raises(ValueError, match=r"no feature\(s\) \['observation.depth'\]"):
        read(v30, tmp_path, obs_features=["observation.depth"])
