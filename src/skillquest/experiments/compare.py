"""`skillquest compare`: several policies trained on the same data, evaluated on the same
seeds and episodes, one chunk timed at batch 1 each.

    <out>/<name>/              one run folder per policy (as `skillquest train` writes)
    <out>/comparison.{json,md} success per task side by side, parameters, steps, times
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import torch

from skillquest.analysis.curves import success_per_task
from skillquest.evaluate import EvalConfig, chunk_latency_ms, comparison_table
from skillquest.pipeline import RunConfig, evaluate_run, last_metrics, train_with_data
from skillquest.serialization import atomic_write_text
from skillquest.train import process_state


def compare(
    runs: dict[str, RunConfig],
    out: str | Path,
    config: EvalConfig,
    resume: bool = False,
    latency_repeats: int = 50,
    log_to: Sequence[str] = (),
) -> dict:
    """Train every run (out/<name>), evaluate each on the same seeds and episodes, time
    one chunk at batch 1 on this machine; writes out/comparison.json and .md."""
    out = Path(out)
    infos, results = {}, {}
    for name, run in runs.items():
        run_dir = out / name
        policy, dataset = train_with_data(run, run_dir, resume, log_to)
        infos[name] = evaluate_run(run_dir, config, log_to=log_to)
        one = dataset.batch(torch.tensor([0]))
        last = {s: last_metrics(run_dir, s) for s in policy.training_stages}
        results[name] = {
            "policy": run.policy,
            "preset": run.preset,
            "params_m": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
            "steps": {s: row["step"] for s, row in last.items()},
            "train_s": {s: row["time_s"] for s, row in last.items()},
            "chunk_latency_ms_b1": round(chunk_latency_ms(policy, one, latency_repeats), 2),
            "chunk_length": policy.predict_action_chunk(one).shape[1],
            "execution_horizon": policy.execution_horizon,
            "mean_task_pc_success": infos[name]["overall"]["mean_task_pc_success"],
            "per_task": success_per_task(infos[name]),
        }
    rows = {
        "parameters (M)": {n: f"{r['params_m']:.2f}" for n, r in results.items()},
        "gradient steps": {n: "+".join(map(str, r["steps"].values())) for n, r in results.items()},
        "training time (s)": {n: f"{sum(r['train_s'].values()):.0f}" for n, r in results.items()},
        "chunk latency, batch 1 (ms)": {
            n: f"{r['chunk_latency_ms_b1']:.1f}" for n, r in results.items()
        },
        "actions executed / predicted": {
            n: f"{r['execution_horizon']} / {r['chunk_length']}" for n, r in results.items()
        },
    }
    summary = {
        "eval": asdict(config),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "runs": results,
    }
    if process_state().is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "comparison.json", json.dumps(summary, indent=2) + "\n")
        atomic_write_text(out / "comparison.md", comparison_table(infos, rows))
    return summary
