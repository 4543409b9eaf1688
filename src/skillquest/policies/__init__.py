"""Policies: one module per policy behind the interface in `base`, and their registry.

A new policy is a module here plus one line in `POLICIES`: the trainer, the evaluator and
the CLI find it by name.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from skillquest.policies.act import ACTPolicy, act_config
from skillquest.policies.base import Policy
from skillquest.policies.diffusion import DiffusionPolicy, diffusion_config
from skillquest.policies.quest import QuestPolicy, quest_config
from skillquest.policies.resnet_t import ResNetTPolicy, resnet_t_config
from skillquest.policies.vqbet import VQBeTPolicy, vqbet_config
from skillquest.serialization import CONFIG_NAME, read_json

# name -> (class, config builder: (preset, action_dim, obs_shapes, **fields) -> config)
POLICIES: dict[str, tuple[type[Policy], Callable[..., Any]]] = {
    "act": (ACTPolicy, act_config),
    "diffusion": (DiffusionPolicy, diffusion_config),
    "quest": (QuestPolicy, quest_config),
    "resnet_t": (ResNetTPolicy, resnet_t_config),
    "vqbet": (VQBeTPolicy, vqbet_config),
}


def policy_config(
    name: str, preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **fields: Any
) -> Any:
    """The config of policy `name` from its preset and `fields` (checked, nothing built)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {sorted(POLICIES)}")
    return POLICIES[name][1](preset, action_dim, obs_shapes, **fields)


def make_policy(
    name: str, preset: str, action_dim: int, obs_shapes: dict[str, tuple[int, ...]], **fields: Any
) -> Policy:
    return POLICIES[name][0](policy_config(name, preset, action_dim, obs_shapes, **fields))


def load_policy(directory: str | Path) -> Policy:
    """Whatever policy `save_pretrained` wrote to `directory`."""
    path = Path(directory) / CONFIG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no {CONFIG_NAME} in {directory}: not a saved policy")
    model = read_json(path).get("model")
    classes = {cls.__name__: cls for cls, _ in POLICIES.values()}
    if model not in classes:
        raise ValueError(f"{path}: unknown model {model!r}; known: {sorted(classes)}")
    return classes[model].from_pretrained(directory)


__all__ = ["POLICIES", "Policy", "load_policy", "make_policy", "policy_config"]
