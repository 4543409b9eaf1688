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


def test_flipped_corner4_is_the_authors_corner_camera():
    """The authors' `corner_rgb` (quest/utils/metaworld_utils.py, MetaWorldWrapper): corner2
    moved to (0.75, 0.075, 0.7), rendered by gymnasium's OffScreenViewer (an upright image)
    and flipped vertically. MetaWorld v3's corner4 sits there with corner2's orientation; our
    corner4_rgb must be that image pixel for pixel, and no other camera is."""
    import mujoco
    from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

    size = 64
    env = mw.make_env("pick-place", 3, ("corner4_rgb", "corner2_rgb"), size)
    try:
        mw.reset(env, 3)
        before = mw.render_camera(env, "corner2")
        corner2 = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        assert corner2 == 2  # the authors set model.cam_pos[2]
        env.model.cam_pos[corner2] = [0.75, 0.075, 0.7]
        mujoco.mj_forward(env.model, env.data)  # the camera's world pose, as after a reset
        ours = {"corner4": mw.render_camera(env, "corner4"), "corner2": before}
        viewer = OffScreenViewer(env.model, env.data, size, size)
        authors = viewer.render("rgb_array", camera_id=corner2)[::-1].transpose(2, 0, 1)
        viewer.close()
    finally:
        mw.close(env)
    assert authors.std() > 5  # a scene
    np.testing.assert_array_equal(ours["corner4"], authors)
    assert np.abs(ours["corner2"].astype(int) - authors).mean() > 10
