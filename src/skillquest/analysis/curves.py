"""Training curves and success per task of runs, overlaid: `skillquest plot`.

Reads only a run folder's files (each stage's metrics.jsonl, the newest evaluation's
eval_info.json), so it works on runs from other machines and needs no torch.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from skillquest.analysis.figures import pyplot

# Plotted per stage where the stage logs them (codebook usage: QueST's tokenizer).
CURVES = ("loss", "lr", "codebook_usage", "samples_per_s")


def read_metrics(run_dir: str | Path) -> dict[str, list[dict]]:
    """stage -> its logged rows, in the order the run trained them."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    order: list[str] = []
    config = run_dir / "config.json"
    if config.is_file():
        order = list(json.loads(config.read_text()).get("stages", {}))
    found = sorted(p.parent.name for p in run_dir.glob("*/metrics.jsonl"))
    stages = [s for s in order if s in found] + [s for s in found if s not in order]
    if not stages:
        raise FileNotFoundError(f"no <stage>/metrics.jsonl in {run_dir}: not a trained run folder")
    metrics = {}
    for stage in stages:
        path = run_dir / stage / "metrics.jsonl"
        rows = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise ValueError(f"{path}, line {n}: not JSON ({e})") from e
        metrics[stage] = rows
    return metrics


def success_per_task(info: dict) -> dict[str, float]:
    """Task -> success % of an eval_info."""
    return {t["task"]: t["pc_success"] for t in info["per_task"]}


def read_success(run_dir: str | Path) -> dict[str, float] | None:
    """Success per task of the run's newest evaluation (eval/latest.json), or None."""
    pointer = Path(run_dir) / "eval" / "latest.json"
    if not pointer.is_file():
        return None
    folder = pointer.parent / json.loads(pointer.read_text())["folder"]
    return success_per_task(json.loads((folder / "eval_info.json").read_text()))


def labels(runs: Sequence[Path]) -> list[str]:
    """Each run's folder name, or its whole path where two names are the same."""
    names = [r.name for r in runs]
    return names if len(set(names)) == len(names) else [str(r) for r in runs]


def plot_runs(runs: Sequence[str | Path], out: str | Path) -> list[Path]:
    """`out/<stage>.png` (the curves of `CURVES` each stage logs, a line per run) and
    `out/success.png` (success per task, a bar per run) when a run was evaluated."""
    runs = [Path(r) for r in runs]
    if not runs:
        raise ValueError("give at least one run folder")
    metrics = [read_metrics(r) for r in runs]
    names = labels(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
    written = []
    stages = list(dict.fromkeys(s for m in metrics for s in m))
    for stage in stages:
        keys = [k for k in CURVES if any(k in row for m in metrics for row in m.get(stage, ()))]
        fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
        for ax, key in zip(axes[0], keys, strict=True):
            for name, m in zip(names, metrics, strict=True):
                rows = [r for r in m.get(stage, ()) if key in r]
                if rows:
                    ax.plot([r["step"] for r in rows], [r[key] for r in rows], label=name)
            ax.set_xlabel("step")
            ax.set_title(key.replace("_", " "))
            if key == "loss":
                ax.set_yscale("log")
        axes[0][0].legend(fontsize=7)
        fig.suptitle(f"{stage} stage")
        fig.tight_layout()
        written.append(out / f"{stage}.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    success = {n: s for n, r in zip(names, runs, strict=True) if (s := read_success(r))}
    if success:
        tasks = list(dict.fromkeys(t for s in success.values() for t in s))
        width = 0.8 / len(success)
        fig, ax = plt.subplots(figsize=(max(6.0, 0.5 * len(tasks) * len(success)), 4))
        for i, (name, per_task) in enumerate(success.items()):
            xs = [j + i * width for j, t in enumerate(tasks) if t in per_task]
            ax.bar(xs, [per_task[t] for t in tasks if t in per_task], width, label=name)
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], tasks, rotation=90)
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(out / "success.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written
