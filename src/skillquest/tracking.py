"""Experiment tracking: where a run's numbers go besides its own files.

Every stage always writes `metrics.jsonl` and every evaluation `eval_info.json` (the run
folder is the record). `--log-to tensorboard,wandb` also sends them to TensorBoard
(`<run>/tensorboard/`) and/or Weights & Biases: one W&B run per run folder, its id kept in
`<run>/wandb_id`, so that the training stages, a resumed session and later evaluations all
land in the same W&B run. Without a network W&B writes an offline run (`WANDB_MODE=offline`)
to sync later with `wandb sync`.

Training metrics are logged as `<stage>/<name>` against that stage's own step
(`<stage>/step`), evaluations as `eval/<setting>/<task>` success.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

BACKENDS = ("jsonl", "tensorboard", "wandb")


def parse_log_to(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """`jsonl,tensorboard,wandb` as the backends beyond JSONL (which is always written)."""
    names = text.split(",") if isinstance(text, str) else list(text or ())
    names = [n.strip() for n in names if n.strip()]
    unknown = sorted(set(names) - set(BACKENDS))
    if unknown:
        raise ValueError(f"unknown backend(s) {unknown}; choose from {BACKENDS}")
    return tuple(n for n in dict.fromkeys(names) if n != "jsonl")


class Tracker:
    """TensorBoard and/or W&B for one run folder; with no backends every call is a no-op.
    Only the main process of a launch should make one with backends."""

    def __init__(
        self,
        run_dir: str | Path,
        backends: Sequence[str] = (),
        config: Mapping[str, Any] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.backends = parse_log_to(backends)
        self._writers: dict[str, Any] = {}  # stage -> TensorBoard SummaryWriter
        self._started: set[str] = set()
        self._wandb: Any = None
        if "wandb" in self.backends:
            self._wandb = _wandb_run(self.run_dir, dict(config or {}))

    def start_stage(self, stage: str, step: int) -> None:
        """A training stage begins (`step` 0) or resumes from a checkpoint at `step`; once
        per stage (later calls do nothing)."""
        if stage in self._started:
            return
        self._started.add(stage)
        if "tensorboard" in self.backends:
            # purge_step: a resumed stage drops the events its previous session logged past
            # the checkpoint it resumes from, as metrics.jsonl does.
            self._writers[stage] = _summary_writer(self.run_dir / "tensorboard" / stage, step)
        if self._wandb is not None:
            self._wandb.define_metric(f"{stage}/*", step_metric=f"{stage}/step")

    def log_metrics(self, stage: str, step: int, metrics: Mapping[str, float]) -> None:
        """One logged row of a training stage."""
        self.start_stage(stage, 0)
        if "tensorboard" in self.backends:
            writer = self._writers[stage]
            for key, value in metrics.items():
                writer.add_scalar(key, value, step)
        if self._wandb is not None:
            row = {f"{stage}/{k}": v for k, v in metrics.items()}
            self._wandb.log({**row, f"{stage}/step": step})

    def log_eval(self, setting: str, info: Mapping[str, Any], videos: Path | None = None) -> None:
        """An evaluation's numbers per task and overall (`info`: eval_info.json; success,
        or action errors offline), and its mp4s when it made some (W&B only: TensorBoard's
        video panel needs moviepy)."""
        if not self.backends:
            return
        values = {}
        for task in info["per_task"]:
            for key, value in task.items():
                if key not in ("task", "task_id") and isinstance(value, int | float):
                    values[f"{task['task']}/{key}"] = value
        for key, value in info["overall"].items():
            if isinstance(value, int | float):
                values[f"overall/{key}"] = value
        if "tensorboard" in self.backends:
            # Not start_stage: evaluations have no training step for W&B to plot against.
            if "eval" not in self._writers:
                self._writers["eval"] = _summary_writer(self.run_dir / "tensorboard" / "eval", 0)
            writer = self._writers["eval"]
            for key, value in values.items():
                writer.add_scalar(f"{setting}/{key}", value, 0)
            writer.flush()
        if self._wandb is not None:
            import wandb

            row: dict[str, Any] = {f"eval/{setting}/{k}": v for k, v in values.items()}
            for path in sorted(videos.glob("*.mp4")) if videos and videos.is_dir() else ():
                row[f"eval/{setting}/video/{path.stem}"] = wandb.Video(str(path), format="mp4")
            self._wandb.log(row)

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()
        self._started.clear()
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _summary_writer(directory: Path, step: int) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise ImportError(
            "--log-to tensorboard needs the tensorboard package: pip install tensorboard"
        ) from e
    return SummaryWriter(str(directory), purge_step=step + 1 if step else None)


def _wandb_run(run_dir: Path, config: dict[str, Any]) -> Any:
    try:
        import wandb
    except ImportError as e:
        raise ImportError("--log-to wandb needs the wandb package: pip install wandb") from e
    run_dir.mkdir(parents=True, exist_ok=True)
    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.is_file() else secrets.token_hex(4)
    id_file.write_text(run_id + "\n")
    return wandb.init(
        project=os.environ.get("WANDB_PROJECT", "skillquest"),
        name=run_dir.name,
        id=run_id,
        resume="allow",
        dir=str(run_dir),
        config=config,
    )
