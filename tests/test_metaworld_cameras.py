"""Camera observations: rendered offscreen (software EGL on a CPU), stored as uint8 images."""

import h5py
import numpy as np
import pytest
import torch

from skillquest.data.collect import CollectConfig, collect
from skillquest.data.dataset import DemoDataset
from skillquest.envs import metaworld as mw
from skillquest.pipeline import task_ids


def test_collect_and_read_camera_images(tmp_path):
    config = CollectConfig(
        tasks=("reach",),
        out_dir=str(tmp_path),
        num_demos=1,
        obs_keys=("robot_state", "corner2_rgb"),
        image_size=32,
        workers=1,
    )
    (path,) = collect(config)
    with h5py.File(path) as f:
        images = f["data/demo_0/obs/corner2_rgb"][:]
        n = f["data/demo_0"].attrs["num_samples"]
    assert images.shape == (n, 3, 32, 32) and images.dtype == np.uint8
    assert images.std() > 5  # a scene, not a blank frame
    ds = DemoDataset([path], ("corner2_rgb",), task_ids())
    batch = ds.batch(torch.tensor([0, n - 1]))
    assert batch["obs"]["corner2_rgb"].shape == (2, 1, 3, 32, 32)
    assert mw.obs_shape("corner2_rgb", 32) == (3, 32, 32)


def test_eval_of_a_camera_policy_writes_videos(tmp_path):
    pytest.importorskip("imageio_ffmpeg")  # the `video` extra
    from conftest import TINY_PRIOR, TINY_TOKENIZER

    from skillquest.evaluate import EvalConfig, evaluate_metaworld
    from skillquest.policies.quest import QuestPolicy, quest_config

    shapes = {"corner2_rgb": (3, 32, 32), "robot_state": (8,)}
    config = quest_config(
        "paper", 4, shapes, num_tasks=50, tokenizer=TINY_TOKENIZER, image_embed_dim=16, **TINY_PRIOR
    )
    policy = QuestPolicy(config)
    eval_config = EvalConfig(episodes=2, max_steps=12, envs_per_task=2, videos=1)
    info = evaluate_metaworld(policy, ("reach",), task_ids(), eval_config, tmp_path)
    assert info["per_task"][0]["n_episodes"] == 2
    videos = list((tmp_path / "videos").glob("reach_ep0_*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
