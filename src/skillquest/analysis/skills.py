"""What a QueST run's skill tokenizer learned, on its demonstrations (and held-out tasks'):

- the skill space: a t-SNE of every window's skill-token codes, for groups of similar tasks
  (the paper's figure: colour by task, transparency by progress through the episode);
- codebook usage: how often each of the codes occurs over the dataset, the fraction used and
  the perplexity (exp of the entropy of the code frequencies: the number of equally used
  codes that would give the same spread);
- reconstruction L1 per task, training tasks against held-out ones (padded steps excluded),
  and, given an evaluation of the run, its rank correlation with success per task.

`analyze(run_dir, out_dir, ...)` writes skill_space.png, codebook_usage.png,
reconstruction.png, summary.json and summary.md.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from skillquest import pipeline
from skillquest.analysis.curves import read_success, success_per_task
from skillquest.analysis.figures import pyplot
from skillquest.data.dataset import DemoDataset
from skillquest.policies import load_policy
from skillquest.policies.base import eval_mode
from skillquest.serialization import atomic_write_text, read_json
from skillquest.tokenizer import SkillTokenizer


@torch.no_grad()
def encode_windows(
    tokenizer: SkillTokenizer, dataset: DemoDataset, starts: torch.Tensor, batch_size: int = 512
) -> dict[str, torch.Tensor]:
    """Per window starting at `starts`: skill tokens (N, n), their codes flattened (N, n·d),
    the reconstruction's L1 over unpadded steps (N,), the task id and the progress through
    its episode (0 at the start, 1 at the last step)."""
    out: dict[str, list[torch.Tensor]] = defaultdict(list)
    with eval_mode(tokenizer):
        for i in tqdm(range(0, len(starts), batch_size), desc="encode windows", unit="batch"):
            index = starts[i : i + batch_size]
            batch = dataset.batch(index)
            actions, keep = batch["actions"], ~batch["action_is_pad"]
            tokens = tokenizer.encode(actions)
            codes = tokenizer.tokens_to_codes(tokens)
            error = (tokenizer.decode(tokens) - actions).abs().mean(-1)
            out["tokens"].append(tokens)
            out["codes"].append(codes.flatten(1).float())
            out["l1"].append((error * keep).sum(1) / keep.sum(1))
            out["task_id"].append(batch["task_id"])
            start, end = dataset.episode_start[index], dataset.episode_end[index]
            out["progress"].append((index - start) / (end - start).clamp_min(1))
    return {k: torch.cat(v) for k, v in out.items()}


def codebook_usage(tokens: torch.Tensor, codebook_size: int) -> dict[str, float | list[int]]:
    counts = torch.bincount(tokens.flatten(), minlength=codebook_size)
    p = counts[counts > 0].double() / counts.sum()
    return {
        "counts": counts.tolist(),
        "used_fraction": float((counts > 0).float().mean()),
        "perplexity": float(torch.exp(-(p * p.log()).sum())),
    }


def task_groups(tasks: Sequence[str], max_groups: int = 6) -> dict[str, list[str]]:
    """Tasks grouped by the first word of their names (button-press-*, door-*, push-*...),
    the largest groups first; groups of one task are left out."""
    groups: dict[str, list[str]] = defaultdict(list)
    for task in tasks:
        groups[task.split("-")[0]].append(task)
    ranked = sorted((g for g in groups.items() if len(g[1]) > 1), key=lambda g: -len(g[1]))
    return dict(ranked[:max_groups])


def skill_space_figure(
    features: dict[str, torch.Tensor],
    names: dict[int, str],
    groups: dict[str, list[str]],
    path: Path,
    seed: int = 0,
) -> None:
    from sklearn.manifold import TSNE

    plt = pyplot()
    cols = min(3, len(groups))
    rows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4.5 * rows), squeeze=False)
    ids = {t: i for i, t in names.items()}
    for ax, (group, tasks) in zip(axes.flat, groups.items(), strict=False):
        rows_of = [torch.nonzero(features["task_id"] == ids[t]).squeeze(1) for t in tasks]
        picked = torch.cat(rows_of)
        perplexity = min(30.0, max(2.0, (len(picked) - 1) / 3))
        points = TSNE(perplexity=perplexity, init="pca", random_state=seed).fit_transform(
            features["codes"][picked].numpy()
        )
        offset = 0
        for task, rows_t, colour in zip(tasks, rows_of, plt.cm.tab10.colors, strict=False):
            p = points[offset : offset + len(rows_t)]
            alpha = 0.15 + 0.85 * features["progress"][rows_t].numpy()
            ax.scatter(p[:, 0], p[:, 1], s=4, color=colour, alpha=alpha, label=task)
            offset += len(rows_t)
        ax.set_title(f"{group}-* tasks")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(fontsize=7, markerscale=3, loc="best")
    for ax in list(axes.flat)[len(groups) :]:
        ax.axis("off")
    fig.suptitle(
        "Skill space: t-SNE of skill-token codes\nfaint: start of the episode, solid: end",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _bar_figure(values: dict[str, float], title: str, ylabel: str, path: Path, colours=None):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 0.28 * len(values)), 4))
    ax.bar(range(len(values)), list(values.values()), color=colours)
    ax.set_xticks(range(len(values)), list(values), rotation=90, fontsize=7)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def analyze(
    policy,
    dataset: DemoDataset,
    out_dir: str | Path,
    heldout: DemoDataset | None = None,
    max_windows: int = 20_000,
    seed: int = 0,
    success: dict[str, float] | None = None,
) -> dict:
    """Skill space, codebook usage and per-task reconstruction of `policy`'s tokenizer on
    `dataset` (and `heldout`); writes the figures and summaries into `out_dir`. `success`
    (task -> %, from an evaluation) adds its Spearman correlation with the training tasks'
    reconstruction L1."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tokenizer: SkillTokenizer = policy.tokenizer
    generator = torch.Generator().manual_seed(seed)

    def sample(data: DemoDataset) -> dict[str, torch.Tensor]:
        n = len(data)
        starts = torch.randperm(n, generator=generator)[: min(n, max_windows)].sort().values
        return encode_windows(tokenizer, data, starts)

    names = {i: t for t, i in pipeline.task_ids().items()}
    train = sample(dataset)
    usage = codebook_usage(train["tokens"], tokenizer.codebook_size)
    per_task: dict[str, dict[str, float]] = {}  # split -> task -> L1
    for split, data, features in (("training", dataset, train), ("held-out", heldout, None)):
        if data is None:
            continue
        features = features if features is not None else sample(data)
        per_task[split] = {
            names[i]: round(float(features["l1"][features["task_id"] == i].mean()), 4)
            for i in features["task_id"].unique().tolist()
        }
    groups = task_groups(dataset.tasks)
    if groups:
        skill_space_figure(train, names, groups, out / "skill_space.png", seed)
    ranked = sorted(usage["counts"], reverse=True)
    _bar_figure(
        {str(i): c for i, c in enumerate(ranked) if c > 0},
        f"Codebook usage: {usage['used_fraction']:.0%} of {tokenizer.codebook_size} codes, "
        f"perplexity {usage['perplexity']:.0f}",
        "occurrences (codes ranked)",
        out / "codebook_usage.png",
    )
    colours = {"training": "tab:blue", "held-out": "tab:orange"}
    _bar_figure(
        {f"{t} ({s})": v for s, tasks in per_task.items() for t, v in tasks.items()},
        "Reconstruction L1 per task (blue: training demos, orange: held-out)",
        "L1",
        out / "reconstruction.png",
        [colours[s] for s, tasks in per_task.items() for _ in tasks],
    )
    summary = {
        "windows": len(train["tokens"]),
        "codebook_size": tokenizer.codebook_size,
        "codebook_used_fraction": round(usage["used_fraction"], 4),
        "codebook_perplexity": round(usage["perplexity"], 1),
        "tsne_groups": groups,
        "reconstruction_l1": per_task,
        "mean_reconstruction_l1": {
            s: round(float(np.mean(list(t.values()))), 4) for s, t in per_task.items()
        },
    }
    if success is not None:
        summary["success"] = success
        summary["success_vs_reconstruction"] = rank_correlation(per_task["training"], success)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(summary))
    return summary


def rank_correlation(l1: dict[str, float], success: dict[str, float]) -> dict:
    """Spearman's rho (and its p-value) between reconstruction L1 and success over the
    tasks in both: negative when the worse-reconstructed tasks are the less successful."""
    from scipy.stats import spearmanr

    tasks = sorted(set(l1) & set(success))
    if len(tasks) < 3:
        return {"tasks": len(tasks), "spearman": None, "p": None}
    rho, p = spearmanr([l1[t] for t in tasks], [success[t] for t in tasks])
    return {"tasks": len(tasks), "spearman": round(float(rho), 3), "p": float(f"{p:.2g}")}


def analyze_run(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    heldout_data: str | Path | None = None,
    heldout_tasks: Sequence[str] | None = None,
    max_windows: int = 20_000,
    eval_info: str | Path | None = None,
) -> dict:
    """`analyze` for a QueST run folder, on the run's own demonstrations; held-out demos
    (e.g. of ML45's five test tasks, or other demos of the same tasks) from
    `heldout_data`; success per task from `eval_info` (default: the run's newest
    evaluation, if it has one). Default output: <run>/analysis."""
    run_dir = Path(run_dir)
    run = pipeline.load_run_config(run_dir)
    policy = load_policy(run_dir / "policy")
    if not hasattr(policy, "tokenizer"):
        raise ValueError(f"{run_dir}: its policy ({run.policy}) has no skill tokenizer to analyze")
    dataset = pipeline.load_dataset(run, policy, None)
    heldout = None
    if heldout_data is not None:
        if not heldout_tasks:
            raise ValueError("give the held-out tasks (--heldout-tasks) with --heldout-data")
        other = replace(run, data_dir=str(heldout_data), tasks=tuple(heldout_tasks))
        heldout = pipeline.load_dataset(other, policy, None)
    success = success_per_task(read_json(eval_info)) if eval_info else read_success(run_dir)
    out = out_dir or run_dir / "analysis"
    return analyze(policy, dataset, out, heldout, max_windows, success=success)


def summary_markdown(summary: dict) -> str:
    success = summary.get("success")  # task -> %, when the run's evaluation was given
    extra = ("", "") if success is None else (" success % |", "---|")
    lines = [
        "# Skill tokenizer analysis",
        "",
        f"{summary['windows']} windows. Codebook: {summary['codebook_used_fraction']:.1%} of "
        f"{summary['codebook_size']} codes used, perplexity {summary['codebook_perplexity']}.",
        "",
        "![skill space](skill_space.png)" if summary["tsne_groups"] else "",
        "![codebook usage](codebook_usage.png)",
        "![reconstruction](reconstruction.png)",
        "",
        "| demos | task | reconstruction L1 |" + extra[0],
        "|---|---|---|" + extra[1],
    ]

    def row(split: str, task: str, l1: str) -> str:
        if success is None:
            return f"| {split} | {task} | {l1} |"
        rate = success.get(task) if split == "training" else None
        return f"| {split} | {task} | {l1} | {'–' if rate is None else f'{rate:.0f}'} |"

    for split, tasks in summary["reconstruction_l1"].items():
        lines += [row(split, task, f"{l1:.4f}") for task, l1 in tasks.items()]
        lines.append(row(split, "**mean**", f"**{summary['mean_reconstruction_l1'][split]:.4f}**"))
    if "success_vs_reconstruction" in summary:
        c = summary["success_vs_reconstruction"]
        lines += [
            "",
            f"Reconstruction L1 against success over {c['tasks']} training tasks: Spearman "
            f"rho {c['spearman']} (p {c['p']}).",
        ]
    return "\n".join(lines) + "\n"
