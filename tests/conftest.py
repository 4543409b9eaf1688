import h5py
import numpy as np
import pytest
import torch

from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.tokenizer import SkillTokenizer, TokenizerConfig

TINY_TOKENIZER = {
    "encoder_dim": 32,
    "decoder_dim": 32,
    "encoder_heads": 2,
    "decoder_heads": 2,
    "encoder_layers": 1,
    "decoder_layers": 2,
    "conv_groups": 4,
}
TINY_PRIOR = {"prior_dim": 48, "prior_layers": 2, "prior_heads": 2, "lowdim_embed_dim": 16}


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(2)


def tiny_tokenizer(**overrides) -> SkillTokenizer:
    return SkillTokenizer(TokenizerConfig(action_dim=3, **{**TINY_TOKENIZER, **overrides}))


def tiny_policy(tokenizer=None, obs_shapes=None, **overrides) -> QuestPolicy:
    config = quest_config(
        "paper",
        action_dim=3,
        obs_shapes=obs_shapes or {"state": (5,)},
        tokenizer={**TINY_TOKENIZER, **(tokenizer or {})},
        **{"num_tasks": 4, **TINY_PRIOR, **overrides},
    )
    return QuestPolicy(config)


def batch_for(policy: QuestPolicy, b: int = 4, with_actions: bool = True) -> dict:
    c = policy.config
    obs = {}
    for key, shape in c.obs_shapes.items():
        if len(shape) == 3:
            obs[key] = torch.randint(0, 256, (b, c.obs_history, *shape), dtype=torch.uint8)
        else:
            obs[key] = torch.randn(b, c.obs_history, *shape)
    batch = {"obs": obs}
    if c.num_tasks is not None:
        batch["task_id"] = torch.randint(0, c.num_tasks, (b,))
    else:
        batch["task_emb"] = torch.randn(b, c.task_emb_dim)
    if with_actions:
        t = c.tokenizer.sequence_length
        batch["actions"] = smooth_actions(b, t, c.tokenizer.action_dim)
        batch["action_is_pad"] = torch.zeros(b, t, dtype=torch.bool)
    return batch


def smooth_actions(b: int, t: int, a: int, seed: int = 0) -> torch.Tensor:
    """Smooth trajectories in [-1, 1]: a random sum of two low-frequency sinusoids."""
    g = torch.Generator().manual_seed(seed)
    time = torch.linspace(0, 1, t)[None, :, None]
    freq = torch.rand(b, 1, a, generator=g) * 2 + 0.5
    phase = torch.rand(b, 1, a, generator=g) * 6.28
    amp = torch.rand(b, 1, a, generator=g) * 0.5 + 0.3
    return (amp * torch.sin(6.28 * freq * time + phase) + 0.1 * torch.cos(3.14 * time)).clamp(-1, 1)


def assert_executes_chunks_in_order(policy, batch: dict, steps: int) -> None:
    """select_action over `steps` steps: one chunk per execution horizon, its first actions
    returned in order (the same global seed gives the same chunk)."""
    torch.manual_seed(0)
    chunk = policy.predict_action_chunk(batch)
    calls = []
    original = policy.predict_chunk
    policy.predict_chunk = lambda b, **kw: calls.append(1) or original(b, **kw)
    torch.manual_seed(0)
    policy.reset()
    actions = [policy.select_action(batch) for _ in range(steps)]
    horizon = policy.execution_horizon
    assert len(calls) == -(-steps // horizon)
    torch.testing.assert_close(torch.stack(actions[:horizon], 1), chunk[:, :horizon])


def write_synthetic_demos(folder, tasks, demos: int = 2, steps: int = 40) -> list[str]:
    """MetaWorld-shaped demos in our layout (4-d actions, 39-d obs_gt), no simulator."""
    rng = np.random.default_rng(0)
    files = []
    for task in tasks:
        path = folder / f"{task}.hdf5"
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            data.attrs["task"] = task
            for i in range(demos):
                demo = data.create_group(f"demo_{i}")
                demo["actions"] = rng.uniform(-1, 1, (steps, 4))
                demo["obs/obs_gt"] = rng.normal(size=(steps, 39))
        files.append(str(path))
    return files
