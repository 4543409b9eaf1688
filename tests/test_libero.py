"""LIBERO: the official file layout through the reader, instruction embeddings, and (when the
`libero` extra is installed) a real task under a policy through the rollout loop."""

import importlib.util
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from skillquest.data import language
from skillquest.data.dataset import DemoDataset, task_name
from skillquest.pipeline import latest_eval

TASK = "KITCHEN_SCENE3_turn_on_the_stove"
INSTRUCTION = "turn on the stove"


def write_libero_file(path, lengths=(12, 9, 15, 10), size=16):
    """A file in the official LIBERO layout (robomimic: images (T, H, W, 3))."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen_tabletop_manipulation",
                "language_instruction": INSTRUCTION,
            }
        )
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Kitchen_Tabletop_Manipulation"})
        for i, n in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            demo["actions"] = rng.uniform(-1, 1, (n, 7))
            obs = demo.create_group("obs")
            obs["agentview_rgb"] = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
            obs["eye_in_hand_rgb"] = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
            obs["joint_states"] = rng.normal(size=(n, 7))
            obs["gripper_states"] = rng.normal(size=(n, 2))
            obs["ee_states"] = rng.normal(size=(n, 6))
            demo.attrs["num_samples"] = n
    return path


def test_official_layout_round_trips_through_the_reader(tmp_path):
    path = write_libero_file(tmp_path / f"{TASK}_demo.hdf5")
    assert task_name(path) == TASK
    keys = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states")
    embs = language.embed_instructions([INSTRUCTION], "hash")
    ds = DemoDataset(
        [path],
        keys,
        {TASK: 7},
        sequence_length=4,
        demo_indices=(1, 3),
        task_embs={TASK: embs[INSTRUCTION]},
    )
    assert ds.num_episodes == 2 and len(ds) == 9 + 10
    assert ds.obs_shapes == {
        "agentview_rgb": (3, 16, 16),
        "eye_in_hand_rgb": (3, 16, 16),
        "joint_states": (7,),
        "gripper_states": (2,),
    }
    with h5py.File(path) as f:
        image = f["data/demo_3/obs/agentview_rgb"][2]  # (H, W, 3)
        actions = f["data/demo_1/actions"][:4]
    assert ds.obs["agentview_rgb"].dtype == torch.uint8
    assert torch.equal(ds.obs["agentview_rgb"][9 + 2], torch.from_numpy(image).permute(2, 0, 1))
    batch = ds.batch(torch.tensor([0, 9 + 2]))
    assert torch.allclose(batch["actions"][0], torch.from_numpy(actions).float())
    assert batch["task_id"].tolist() == [7, 7]
    assert torch.equal(batch["task_emb"], embs[INSTRUCTION].expand(2, -1))
    with pytest.raises(ValueError, match=r"no demos \[9\]"):
        DemoDataset([path], keys, {TASK: 0}, demo_indices=(1, 9))
    with pytest.raises(ValueError, match="not both"):
        DemoDataset([path], keys, {TASK: 0}, num_demos=2, demo_indices=(1,))
    with pytest.raises(ValueError, match="no task embedding"):
        DemoDataset([path], keys, {TASK: 0}, task_embs={"other": embs[INSTRUCTION]})


def test_hash_embeddings_tell_instructions_apart_and_are_cached(tmp_path, monkeypatch):
    texts = ["turn on the stove", "open the top drawer of the cabinet", "Turn on the stove."]
    embs = language.embed_instructions(texts, "hash", cache_dir=tmp_path)
    assert all(e.shape == (language.HASH_DIM,) for e in embs.values())
    assert torch.allclose(embs[texts[0]].norm(), torch.tensor(1.0))
    assert torch.equal(embs[texts[0]], embs[texts[2]])  # the same words
    assert (embs[texts[0]] - embs[texts[1]]).abs().max() > 0.1
    # The second call reads the cache instead of running the encoder.
    monkeypatch.setattr(language, "hash_embedding", lambda *a: pytest.fail("recomputed"))
    again = language.embed_instructions(texts[:2], "hash", cache_dir=tmp_path)
    assert torch.equal(again[texts[1]], embs[texts[1]])
    with pytest.raises(ValueError, match="unknown text encoder"):
        language.embed_instructions(texts, "bert")


def tiny_clip(folder):
    """A randomly initialized CLIP text tower with a letters-only vocabulary, saved like a
    downloaded one (config, weights, tokenizer files)."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    folder.mkdir()
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in "abcdefghijklmnopqrstuvwxyz":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt")).save_pretrained(folder)
    config = CLIPTextConfig(
        vocab_size=len(vocab),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        max_position_embeddings=32,
        projection_dim=16,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    torch.manual_seed(0)
    model = CLIPTextModelWithProjection(config).eval()
    model.save_pretrained(folder)
    return model


def test_clip_text_encoder_from_a_local_folder(tmp_path):
    pytest.importorskip("transformers")
    from transformers import AutoTokenizer

    model = tiny_clip(tmp_path / "clip")
    texts = ["turn on the stove", "open the drawer"]
    embs = language.embed_instructions(texts, "clip", str(tmp_path / "clip"))
    assert all(e.shape == (16,) for e in embs.values())
    assert not torch.allclose(embs[texts[0]], embs[texts[1]])
    # Padding to 25 tokens does not change the embedding (causal text tower, EOS pooling).
    tokens = AutoTokenizer.from_pretrained(tmp_path / "clip")(texts[0], return_tensors="pt")
    with torch.no_grad():
        alone = model(**tokens).text_embeds[0]
    assert torch.allclose(embs[texts[0]], alone, atol=1e-5)
    with pytest.raises(FileNotFoundError, match="'hash'"):
        language.embed_instructions(texts, "clip", str(tmp_path / "no-clip"))


needs_libero = pytest.mark.skipif(
    importlib.util.find_spec("libero") is None,
    reason="needs the libero extra: pip install '.[libero]' && pip install --no-deps libero==0.1.1",
)


def cli(*args: str) -> None:
    """The CLI in its own process: MuJoCo's GL context must not meet the forked collection
    workers of other tests."""
    subprocess.run([sys.executable, "-m", "skillquest.cli", *args], check=True, timeout=600)


@needs_libero
def test_train_and_evaluate_a_real_libero_task_through_the_cli(tmp_path):
    """Synthetic demos of a real LIBERO-LONG task train a policy (hash instruction embedding);
    the evaluation creates the task, starts from its shipped initial state and runs the
    reference's 600 steps."""
    task = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
    (tmp_path / "libero_10").mkdir()
    write_libero_file(tmp_path / "libero_10" / f"{task}_demo.hdf5", lengths=(40, 40, 40))
    run = tmp_path / "run"
    cli(
        "train",
        "--suite",
        "libero_10",
        "--data",
        str(tmp_path),
        "--tasks",
        task,
        "--obs-keys",
        "joint_states,gripper_states,ee_states",
        "--text-encoder",
        "hash",
        "--steps",
        "tokenizer=2,prior=2",
        "--batch-size",
        "8",
        "--run",
        str(run),
        "--demo-indices",
        "0,2",
    )
    assert json.loads((run / "config.json").read_text())["demo_indices"] == [0, 2]
    assert (run / "task_embs.safetensors").exists()
    cli("eval", "--run", str(run), "--episodes", "1", "--envs-per-task", "1")
    info = latest_eval(run)
    assert info["per_task"][0]["task"] == task and info["overall"]["n_episodes"] == 1
    assert info["per_task"][0]["metrics"]["episode_lengths"] == [600]  # no success by chance


@needs_libero
def test_libero_cameras_render_under_a_policy(tmp_path):
    code = f"""
import json
from skillquest.data import language
from skillquest.envs import libero
from skillquest.evaluate import EvalConfig, LiberoEnvs, rollout
from skillquest.policies.quest import QuestPolicy, quest_config

keys = ("agentview_rgb", "eye_in_hand_rgb", "joint_states")
task = libero.task_names("libero_10")[0]
assert libero.init_states("libero_10", task).shape[0] == 50
text = libero.instruction("libero_10", task)
config = quest_config(
    "small", action_dim=7, obs_shapes={{k: libero.obs_shape(k) for k in keys}},
    task_emb_dim=language.HASH_DIM,
)
info = rollout(
    QuestPolicy(config), LiberoEnvs("libero_10", keys), [task], {{task: 0}},
    EvalConfig(episodes=2, max_steps=12, envs_per_task=2), {str(tmp_path)!r},
    task_embs={{task: language.embed_instructions([text], "hash")[text]}},
)
print(json.dumps(info["per_task"][0]["metrics"]["episode_lengths"]))
"""
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, timeout=600, capture_output=True, text=True
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [12, 12]
