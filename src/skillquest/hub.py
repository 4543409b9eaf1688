"""Share a trained run on the Hugging Face Hub: `skillquest push --run R --repo-id ID`.

The Hub repo holds the policy as `save_pretrained` writes it (config.json +
model.safetensors, so `from_pretrained("owner/name")` and `load_policy` read it back), the
run's settings (run_config.json), its newest evaluation (eval_info.json, results.md) and a
model card (README.md) that says what the policy is, what it was trained on and how it did.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from skillquest.serialization import CONFIG_NAME, WEIGHTS_NAME, read_json


def hub_folder(run_dir: str | Path, out: str | Path, repo_id: str = "owner/name") -> Path:
    """Write what `push` uploads for the run in `run_dir` into the folder `out`."""
    run_dir, out = Path(run_dir), Path(out)
    policy = run_dir / "policy"
    for name in (CONFIG_NAME, WEIGHTS_NAME):
        if not (policy / name).is_file():
            raise FileNotFoundError(f"{policy / name} not found: train the run to its end first")
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir / 'config.json'} not found: not a skillquest run")
    out.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG_NAME, WEIGHTS_NAME):
        shutil.copy2(policy / name, out / name)
    shutil.copy2(run_dir / "config.json", out / "run_config.json")
    evaluation = _latest_eval_folder(run_dir)
    if evaluation is not None:
        for name in ("eval_info.json", "results.md"):
            if (evaluation / name).is_file():
                shutil.copy2(evaluation / name, out / name)
    (out / "README.md").write_text(model_card(run_dir, evaluation, repo_id))
    return out


def push(
    run_dir: str | Path,
    repo_id: str,
    private: bool = False,
    token: str | None = None,
    api: Any = None,
) -> str:
    """Create (or update) the Hub model repo `repo_id` with the run; returns its URL.
    `api`: an `huggingface_hub.HfApi` (a stand-in in tests)."""
    import tempfile

    from huggingface_hub import HfApi

    api = api or HfApi(token=token)
    with tempfile.TemporaryDirectory() as staging:
        folder = hub_folder(run_dir, staging, repo_id)
        api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        api.upload_folder(
            repo_id=repo_id,
            folder_path=str(folder),
            repo_type="model",
            commit_message=f"skillquest push of {Path(run_dir).name}",
        )
    return f"https://huggingface.co/{repo_id}"


def _latest_eval_folder(run_dir: Path) -> Path | None:
    pointer = run_dir / "eval" / "latest.json"
    if not pointer.is_file():
        return None
    folder = pointer.parent / read_json(pointer)["folder"]
    return folder if (folder / "eval_info.json").is_file() else None


def _parameters(weights: Path) -> int:
    """Parameter count from the safetensors header alone (no tensors loaded)."""
    with open(weights, "rb") as f:
        size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(size))
    count = 0
    for name, entry in header.items():
        if name != "__metadata__":
            n = 1
            for d in entry["shape"]:
                n *= d
            count += n
    return count


def model_card(run_dir: Path, evaluation: Path | None, repo_id: str) -> str:
    """The Hub README: YAML metadata, then policy, training data, stages and evaluation."""
    run = read_json(run_dir / "config.json")
    meta = read_json(run_dir / "policy" / CONFIG_NAME)
    params = _parameters(run_dir / "policy" / WEIGHTS_NAME)
    tasks = run.get("tasks", [])
    lines = [
        "---",
        "library_name: skillquest",
        "pipeline_tag: robotics",
        "tags: [robotics, imitation-learning, quest, skill-tokens, " + run["suite"] + "]",
        "---",
        "",
        f"# {run_dir.name}: {meta['model']} ({run['policy']}, preset `{run['preset']}`)",
        "",
        "Trained with skillquest, an implementation of QueST (Quantized Skill Transformer, "
        "Mete et al., NeurIPS 2024) and its baselines.",
        "",
        "```python",
        "from skillquest.policies import load_policy",
        "",
        f'policy = load_policy("{repo_id}")  # or {meta["model"]}.from_pretrained',
        "```",
        "",
        f"Parameters: {params / 1e6:.2f} M. Observations: {', '.join(run['obs_keys'])}.",
        "",
        "## Training data",
        "",
        f"- suite: {run['suite']}; {len(tasks)} task(s): {', '.join(tasks)}",
        f"- demonstrations: {run['data_dir']}"
        + (f", {run['num_demos']} per task" if run.get("num_demos") else ", all")
        + (f" (demos {run['demo_indices']})" if run.get("demo_indices") else ""),
        f"- protocol: {run['protocol'] or 'none'}"
        + (f"; options over it: {run['overrides']}" if run.get("overrides") else ""),
    ]
    if run.get("finetune_from"):
        lines.append(f"- fine-tuned from: {run['finetune_from']}")
    lines += ["", "## Training stages", "", "| stage | steps | batch | lr | precision | time (s) |"]
    lines.append("|---|---|---|---|---|---|")
    for stage, cfg in run.get("stages", {}).items():
        metrics = run_dir / stage / "metrics.jsonl"
        rows = metrics.read_text().splitlines() if metrics.is_file() else []
        last = json.loads(rows[-1]) if rows else {}
        lines.append(
            f"| {stage} | {last.get('step', cfg['steps'])} | {cfg['batch_size']} | {cfg['lr']:g} "
            f"| {cfg['mixed_precision']} | {last.get('time_s', float('nan')):.0f} |"
        )
    lines += ["", "## Evaluation", ""]
    if evaluation is None:
        lines.append("Not evaluated yet.")
    else:
        lines.append(f"Setting `{evaluation.name}` (episodes, seed, workers, …):")
        lines.append("")
        results = evaluation / "results.md"
        lines.append(results.read_text().strip() if results.is_file() else "(no results.md)")
    lines += [
        "",
        "## Policy config",
        "",
        "```json",
        json.dumps(meta["config"], indent=2),
        "```",
        "",
    ]
    return "\n".join(lines)
