"""Config dataclasses as JSON, weights as safetensors: `save_pretrained` / `from_pretrained`.

A leaf module: it imports nothing else of ours, so every layer may use it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, Self, TypeVar

import safetensors.torch
import torch

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"

C = TypeVar("C")


def config_from_dict(cls: type[C], data: dict[str, Any]) -> C:
    """Build the dataclass `cls` from `data`, refusing fields it does not have.

    Nested dataclass fields are built recursively; JSON lists become tuples where the field
    is typed as a tuple, so a saved config compares equal to the one it came from.
    """
    if not isinstance(data, dict):
        raise TypeError(f"{cls.__name__}: expected a dict of fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"{cls.__name__}: unknown config field(s) {unknown}; known fields: {sorted(known)}"
        )
    values = {}
    for name, value in data.items():
        try:
            values[name] = _coerce(hints[name], value)
        except ValueError as e:
            raise ValueError(f"{cls.__name__}.{name}: {e}") from e
    return cls(**values)


def _coerce(hint: Any, value: Any) -> Any:
    """Turn a JSON value back into the type a dataclass field declares."""
    if value is None:
        return None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return _coerce(options[0], value) if len(options) == 1 else value
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(hint, value)  # type: ignore[arg-type]
    if origin is tuple:
        if not isinstance(value, list | tuple):  # "tasks": "reach" would become r, e, a, …
            raise ValueError(f"expected a list, got {value!r}")
        return tuple(value)
    if origin is dict and isinstance(value, dict):
        _, value_hint = typing.get_args(hint)
        return {k: _coerce(value_hint, v) for k, v in value.items()}
    if origin is typing.Literal and value not in typing.get_args(hint):
        raise ValueError(f"expected one of {typing.get_args(hint)}, got {value!r}")
    # Scalars: a wrong type here would surface later as an obscure error inside torch.
    if hint is bool and not isinstance(value, bool):
        raise ValueError(f"expected true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"expected a number, got {value!r}")
        return float(value)
    if hint is str and not isinstance(value, str):
        raise ValueError(f"expected text, got {value!r}")
    return value


def read_json(path: str | os.PathLike[str]) -> Any:
    """A JSON file's content; a parse error names the file."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); fix or remove it") from e


def config_from_preset(
    cls: type[C], presets: dict[str, dict[str, Any]], preset: str, **fields: Any
) -> C:
    """`cls` built from a named preset's fields, overridden by `fields`."""
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(presets)}")
    return config_from_dict(cls, {**presets[preset], **fields})


def config_to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def _umask_mode() -> int:
    """The mode a plainly created file gets under this process's umask (mkstemp's is 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_text(path: Path, text: str) -> None:
    """Write a file so that a crash leaves either the old file or the new one, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def pretrained_dir(name_or_path: str | os.PathLike[str]) -> Path:
    """A saved model's folder: a local folder, else a Hugging Face Hub repo id (`owner/name`)
    resolved through huggingface_hub's cache (fetched when it is not there yet)."""
    path = Path(name_or_path)
    if path.exists():
        return path
    text = str(name_or_path)
    if not re.fullmatch(r"[\w-][\w.-]*/[\w.-]+", text):
        raise FileNotFoundError(f"{text} does not exist (and is no Hub repo id, owner/name)")
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(text))
    except Exception as e:  # offline and not cached, no such repo, no access, ...
        raise FileNotFoundError(
            f"{text} is not a local folder, and the Hub repo {text} cannot be had: "
            f"{type(e).__name__}: {e}"
        ) from e


def load_weights(module: torch.nn.Module, path: Path) -> None:
    """Load a safetensors file into `module` (strict); a truncated or foreign file is an
    error that names it."""
    try:
        safetensors.torch.load_model(module, path, strict=True)
    except (OSError, RuntimeError, safetensors.SafetensorError) as e:
        message = f"{path} cannot be loaded (truncated, corrupt or of another model): {e}"
        raise ValueError(message) from e


class PretrainedMixin:
    """`save_pretrained(dir)` writes config.json + model.safetensors; `from_pretrained(dir)`
    rebuilds the same model. Subclasses are `nn.Module`s with a `config` dataclass attribute
    and name its class in `config_class`."""

    config_class: ClassVar[type]
    config: Any

    def save_pretrained(self, directory: str | os.PathLike[str]) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = {"model": type(self).__name__, "config": config_to_dict(self.config)}
        module = typing.cast(torch.nn.Module, self)
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{WEIGHTS_NAME}.")
        os.close(fd)
        try:
            safetensors.torch.save_model(module, tmp)
            os.chmod(tmp, _umask_mode())
            os.replace(tmp, directory / WEIGHTS_NAME)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        atomic_write_text(directory / CONFIG_NAME, json.dumps(meta, indent=2) + "\n")
        return directory

    @classmethod
    def load_config(cls, directory: str | os.PathLike[str]) -> Any:
        path = pretrained_dir(directory) / CONFIG_NAME
        if not path.is_file():
            raise FileNotFoundError(f"no {CONFIG_NAME} in {directory}: not a saved {cls.__name__}")
        meta = read_json(path)
        if meta.get("model") != cls.__name__:
            raise ValueError(f"{path} holds a {meta.get('model')!r}, not a {cls.__name__}")
        return config_from_dict(cls.config_class, meta["config"])

    @classmethod
    def from_pretrained(
        cls, directory: str | os.PathLike[str], device: str | torch.device = "cpu"
    ) -> Self:
        """From a folder `save_pretrained` wrote, or a Hub repo id (`skillquest push`)."""
        directory = pretrained_dir(directory)
        config = cls.load_config(directory)
        weights = Path(directory) / WEIGHTS_NAME
        if not weights.is_file():
            raise FileNotFoundError(f"no {WEIGHTS_NAME} in {directory}: the weights are missing")
        model = cls(config)  # type: ignore[call-arg]
        module = typing.cast(torch.nn.Module, model)
        load_weights(module, weights)
        return module.to(device)  # type: ignore[return-value]
