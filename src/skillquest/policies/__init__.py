"""Policies: one module per policy behind the interface in `base`, and their registry.

A new policy is a module here plus one line in `_MODULES`: the trainer, the evaluator and
the CLI find it by name. A policy's module is imported when it is first looked up, so that
listing the names (the CLI's choices) costs no torch import.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from skillquest.policies.base import Policy

# name -> (module, policy class, config builder: (preset, action_dim, obs_shapes, **fields))
_MODULES = {
    "act": ("act", "ACTPolicy", "act_config"),
    "diffusion": ("diffusion", "DiffusionPolicy", "diffusion_config"),
    "quest": ("quest", "QuestPolicy", "quest_config"),
    "resnet_t": ("resnet_t", "ResNetTPolicy", "resnet_t_config"),
    "vqbet": ("vqbet", "VQBeTPolicy", "vqbet_config"),
}


class _Registry(Mapping[str, tuple["type[Policy]", Callable[..., Any]]]):
    """name -> (policy class, config builder), each module imported on first lookup."""

    def __getitem__(self, name: str) -> tuple[type[Policy], Callable[..., Any]]:
        module, cls, builder = _MODULES[name]
        loaded = importlib.import_module(f"skillquest.policies.{module}")
        return getattr(loaded, cls), getattr(loaded, builder)

    def __iter__(self) -> Iterator[str]:
        return iter(_MODULES)

    def __len__(self) -> int:
        return len(_MODULES)


POLICIES = _Registry()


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
    """Whatever policy `save_pretrained` wrote to `directory` (or a Hub repo id holds)."""
    from skillquest.serialization import CONFIG_NAME, pretrained_dir, read_json

    directory = pretrained_dir(directory)
    path = directory / CONFIG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no {CONFIG_NAME} in {directory}: not a saved policy")
    model = read_json(path).get("model")
    classes = {cls.__name__: cls for cls, _ in POLICIES.values()}
    if model not in classes:
        raise ValueError(f"{path}: unknown model {model!r}; known: {sorted(classes)}")
    return classes[model].from_pretrained(directory)


__all__ = ["POLICIES", "load_policy", "make_policy", "policy_config"]
