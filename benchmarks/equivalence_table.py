"""Issue 11's success-equivalence table from the runs of docs/speed/equivalence.sh.

    python benchmarks/equivalence_table.py [--runs runs/equivalence]

One row per (training precision, evaluation setting): the mean over training seeds of the
mean task success, ± its standard error, and per task; a faster mode passes when its mean
is within 2 standard errors (of the difference) of the fp32 one.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np


def mean_se(values: list[float]) -> tuple[float, float]:
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return float(np.mean(values)), se


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs/equivalence")
    args = parser.parse_args()
    rows: dict[tuple[str, str], dict[int, dict]] = defaultdict(dict)
    for info_path in sorted(Path(args.runs).glob("*-seed*/eval/50ep_seed12345*/eval_info.json")):
        run, setting = info_path.parts[-4], info_path.parts[-2]
        precision, seed = run.rsplit("-seed", 1)
        setting = setting.removeprefix("50ep_seed12345").lstrip("_") or "default"
        rows[(precision, setting)][int(seed)] = json.loads(info_path.read_text())
    tasks = [t["task"] for t in next(iter(next(iter(rows.values())).values()))["per_task"]]
    print("| training | evaluation | seeds | mean % ± s.e. | " + " | ".join(tasks) + " |")
    print("|---|---|---|---|" + "---|" * len(tasks))
    means = {}
    for (precision, setting), seeds in sorted(rows.items()):
        m, se = mean_se([i["overall"]["mean_task_pc_success"] for i in seeds.values()])
        means[(precision, setting)] = (m, se, len(seeds))
        per_task = [
            np.mean([next(t["pc_success"] for t in i["per_task"] if t["task"] == task)
                     for i in seeds.values()])
            for task in tasks
        ]  # fmt: skip
        training = {"no": "fp32", "bf16": "bf16 autocast"}.get(precision, precision)
        cells = " | ".join(f"{v:.1f}" for v in per_task)
        print(f"| {training} | {setting} | {len(seeds)} | {m:.1f} ± {se:.1f} | {cells} |")
    print()
    for key, (m, se, n) in sorted(means.items()):
        base_key = ("no", key[1].replace("bf16", "").replace("int8", "").strip("_") or "default")
        if key == base_key or base_key not in means or n < 2:
            continue
        bm, bse, _ = means[base_key]
        bound = 2 * math.hypot(se, bse)
        verdict = "passes" if abs(m - bm) < bound else "differs"
        print(f"- {key[0]} / {key[1]} against fp32 / {base_key[1]}: {m - bm:+.1f} points, 2 s.e. "
              f"= {bound:.1f}: {verdict}")  # fmt: skip


if __name__ == "__main__":
    main()
