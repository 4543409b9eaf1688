"""The paper's MetaWorld experiment: ML45 multitask and 5-shot, for QueST and the baselines.

    collect   ML45's 45 training tasks and 5 held-out ones, 100 noisy-expert rollouts each
              (noise 0.2, failed ones kept), into one data folder;
    pretrain  every policy on the 45 tasks (<out>/<policy>/pretrain);
    multitask evaluation on the 45 tasks, `episodes` each, layouts not in the data;
    5-shot    per seed, the pretrained policy fine-tuned on the first 5 demos of each held-out
              task (all five in one run, as the authors do), 10 evenly spaced checkpoints
              each evaluated, the best reported (<out>/<policy>/fewshot-seed<s>);
              QueST also without decoder fine-tuning and with decoder-loss weight 10;
    report    <out>/report.{md,json}, ml45.png (the paper's two panels beside its numbers).

Every unit skips what is complete and resumes what was killed, so the experiment can be
spread over several sittings. Budgets: `paper` trains for the protocol's epochs with its
optimizer settings; `cpu` gives every policy the same number of gradient steps (QueST's and
VQ-BeT's split over their two stages) with the CPU recipe of `skillquest compare` (AdamW
1e-3, warmup 100, clip 1.0) — the price of two cores, said next to every figure.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from skillquest import pipeline
from skillquest.analysis.curves import success_per_task
from skillquest.analysis.figures import pyplot
from skillquest.data.collect import CollectConfig, collect
from skillquest.envs import metaworld as mw
from skillquest.evaluate import EvalConfig
from skillquest.experiments import paper_ml45
from skillquest.pipeline import RunConfig
from skillquest.policies import POLICIES
from skillquest.protocols import Protocol, get_protocol
from skillquest.serialization import atomic_write_text, read_json
from skillquest.train import TrainConfig

# Policy -> (multitask %, 5-shot %): the means of the paper's appendix tables.
PAPER_ML45 = paper_ml45.means()
# The public reproduction of the authors' code (pairlab/QueST issue #27).
AUTHORS_CODE_REPRODUCTION = {"quest": (84.3, 39.0)}
# Share of the gradient steps per stage under the cpu budget.
STAGE_SHARES = {"quest": {"tokenizer": 0.3, "prior": 0.7}, "vqbet": {"vq": 0.3, "gpt": 0.7}}
CPU_RECIPE = {"lr": 1e-3, "warmup_steps": 100, "grad_clip": 1.0, "batch_size": 128}
FEWSHOT_VARIANTS = {  # QueST's few-shot ablations: name -> RunConfig fields
    "default": {},
    "frozen-decoder": {"finetune_decoder": False},
    "decoder-loss-10": {"decoder_loss_weight": 10.0},
}


@dataclass
class ML45Config:
    out: str = "runs/ml45"
    protocol: str = "metaworld-ml45-state"  # or metaworld-ml45 (images: for GPUs)
    policies: tuple[str, ...] = ("quest", "resnet_t", "act", "diffusion", "vqbet")
    data_dir: str | None = None  # default data/<protocol>
    preset: str = "small"
    budget: str = "cpu"  # cpu | paper
    pretrain_steps: int = 10_000  # cpu budget: gradient steps per policy
    finetune_steps: int = 1_000  # cpu budget: per few-shot run
    seeds: tuple[int, ...] = (0, 1, 2)  # few-shot fine-tuning seeds
    # QueST's few-shot variants to run (FEWSHOT_VARIANTS); the other policies run "default".
    variants: tuple[str, ...] = tuple(FEWSHOT_VARIANTS)
    episodes: int | None = None  # default: the protocol's (50)
    eval_seed: int = 1
    max_steps: int | None = None  # per episode; default MetaWorld's 500
    # Other task sets than ML45's (e.g. for a quick check): comma-separated names.
    tasks: str | None = None
    heldout_tasks: str | None = None
    demos: int | None = None  # collected per task; default the protocol's (100)
    env_workers: int = EvalConfig.env_workers
    collect_workers: int = 2
    # Earlier report.json files whose units this run folder lacks (a unit measured in the
    # run folder wins): results kept when their run folders are gone or on another machine.
    include: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)  # recorded with the report

    def __post_init__(self) -> None:
        self.policies = tuple(self.policies)
        self.seeds = tuple(self.seeds)
        self.variants = tuple(self.variants)
        self.include = tuple(self.include)
        missing = [p for p in self.include if not Path(p).is_file()]
        if missing:
            raise ValueError(f"no report to include at {missing}")
        bad = sorted(set(self.variants) - set(FEWSHOT_VARIANTS))
        if bad or not self.variants:
            raise ValueError(f"few-shot variants {bad}: choose from {list(FEWSHOT_VARIANTS)}")
        unknown = sorted(set(self.policies) - set(POLICIES))
        if unknown:
            raise ValueError(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
        if self.budget not in ("cpu", "paper"):
            raise ValueError(f"budget must be cpu or paper, got {self.budget!r}")
        protocol = get_protocol(self.protocol)
        if protocol.suite != "metaworld" or protocol.few_shot:
            raise ValueError(f"{self.protocol!r} is not a MetaWorld multitask protocol")
        if not self.seeds:
            raise ValueError("give at least one few-shot seed")


def _log(message: str) -> None:
    print(f"[ml45 {time.strftime('%H:%M:%S')}] {message}", flush=True)


def _unit(name: str, done: Callable[[], bool], work: Callable[[], object]) -> None:
    """Run `work` unless `done()`; one log line per finished unit."""
    if done():
        _log(f"{name}: complete, skipped")
        return
    began = time.perf_counter()
    work()
    _log(f"{name}: done in {time.perf_counter() - began:.0f} s")


class ML45:
    def __init__(self, config: ML45Config) -> None:
        self.config = c = config
        self.out = Path(c.out)
        self.protocol: Protocol = get_protocol(c.protocol)
        self.fewshot: Protocol = get_protocol(f"{c.protocol}-5shot")
        self.data_dir = c.data_dir or f"data/{c.protocol}"
        self.train_tasks = tuple(mw.task_set(c.tasks or self.protocol.tasks))
        self.test_tasks = tuple(mw.task_set(c.heldout_tasks or self.fewshot.tasks))
        self.eval = EvalConfig(
            episodes=c.episodes or self.protocol.episodes,
            seed=c.eval_seed,
            max_steps=c.max_steps,
            env_workers=c.env_workers,
        )

    # ---- settings -----------------------------------------------------------------------
    def _stage(self, protocol: Protocol, plan, steps: int | None, seed: int) -> TrainConfig:
        if self.config.budget == "paper":
            return TrainConfig(
                steps=0,
                epochs=plan.epochs,
                batch_size=plan.batch_size,
                lr=protocol.lr,
                min_lr=protocol.min_lr,
                weight_decay=protocol.weight_decay,
                warmup_steps=protocol.warmup_steps,
                grad_clip=protocol.grad_clip,
                num_checkpoints=protocol.num_checkpoints,
                augmentation=protocol.augmentation,
                seed=seed,
            )
        assert steps is not None
        return TrainConfig(
            steps=steps,
            num_checkpoints=protocol.num_checkpoints,
            checkpoint_every=max(1, min(1000, steps // 4)),
            augmentation=protocol.augmentation,
            seed=seed,
            **CPU_RECIPE,
        )

    def pretrain_run(self, policy: str) -> RunConfig:
        plans = self.protocol.stages(policy)
        shares = STAGE_SHARES.get(policy, dict.fromkeys(plans, 1.0))
        stages = {
            s: self._stage(self.protocol, plan, round(self.config.pretrain_steps * shares[s]), 0)
            for s, plan in plans.items()
        }
        return RunConfig(
            data_dir=self.data_dir,
            tasks=self.train_tasks,
            policy=policy,
            obs_keys=self.protocol.obs_keys,
            image_size=self.protocol.image_size,
            preset=self.config.preset,
            stages=stages,
            protocol=self.protocol.name,
        )

    def fewshot_run(self, policy: str, seed: int, variant: str = "default") -> RunConfig:
        stage, plan = next(iter(self.fewshot.stages(policy).items()))
        run = RunConfig(
            data_dir=self.data_dir,
            tasks=self.test_tasks,
            policy=policy,
            obs_keys=self.protocol.obs_keys,
            num_demos=self.fewshot.demos,
            stages={stage: self._stage(self.fewshot, plan, self.config.finetune_steps, seed)},
            finetune_from=str(self.dir(policy)),
            decoder_loss_weight=self.fewshot.decoder_loss_weight if policy == "quest" else None,
            protocol=self.fewshot.name,
        )
        return replace(run, **FEWSHOT_VARIANTS[variant])

    def dir(self, policy: str, seed: int | None = None, variant: str = "default") -> Path:
        if seed is None:
            return self.out / policy / "pretrain"
        return self.out / policy / f"fewshot{_suffix(variant)}-seed{seed}"

    def variants(self, policy: str) -> tuple[str, ...]:
        return self.config.variants if policy == "quest" else ("default",)

    # ---- units --------------------------------------------------------------------------
    def collect(self) -> None:
        keys = tuple(dict.fromkeys(("obs_gt", *self.protocol.obs_keys)))
        for name, tasks in (("train", self.train_tasks), ("held-out", self.test_tasks)):
            config = CollectConfig(
                tasks=tasks,
                out_dir=self.data_dir,
                num_demos=self.config.demos or self.protocol.collect_demos or 100,
                noise=self.protocol.noise if self.protocol.noise is not None else 0.2,
                obs_keys=keys,
                image_size=self.protocol.image_size,
                successful_only=self.protocol.successful_only,
                workers=self.config.collect_workers,
            )
            files = [Path(self.data_dir) / f"{t}.hdf5" for t in tasks]
            _unit(f"collect {name} tasks", lambda f=files: all(p.exists() for p in f),
                  lambda c=config: collect(c))  # fmt: skip

    def _eval_info_path(self, run_dir: Path, best: bool) -> Path | None:
        """Where the run's evaluation of this experiment's setting is (or will be)."""
        if not (run_dir / "config.json").exists():
            return None
        run = pipeline.load_run_config(run_dir)
        return (
            pipeline.eval_folder(run_dir, run, self.eval, best_checkpoint=best) / "eval_info.json"
        )

    def _eval_done(self, run_dir: Path, best: bool) -> bool:
        path = self._eval_info_path(run_dir, best)
        return path is not None and path.exists()

    def _trained(self, run_dir: Path) -> bool:
        return (run_dir / "policy" / "config.json").exists()

    def run_policy(self, policy: str) -> None:
        pre = self.dir(policy)
        _unit(f"{policy} pretrain", lambda: self._trained(pre),
              lambda: pipeline.train(self.pretrain_run(policy), pre, resume=True))  # fmt: skip
        _unit(f"{policy} multitask evaluation", lambda: self._eval_done(pre, False),
              lambda: pipeline.evaluate_run(pre, self.eval))  # fmt: skip
        for variant in self.variants(policy):
            for seed in self.config.seeds:
                run_dir = self.dir(policy, seed, variant)
                run = self.fewshot_run(policy, seed, variant)
                name = f"{policy} 5-shot{_suffix(variant)} seed {seed}"
                _unit(f"{name} fine-tuning", lambda d=run_dir: self._trained(d),
                      lambda r=run, d=run_dir: pipeline.finetune(r, d, resume=True))  # fmt: skip
                _unit(f"{name} checkpoints", lambda d=run_dir: self._eval_done(d, True),
                      lambda d=run_dir: pipeline.evaluate_checkpoints(d, self.eval))  # fmt: skip

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            self.out / "experiment.json", json.dumps(asdict(self.config), indent=2) + "\n"
        )
        self.collect()
        for policy in self.config.policies:
            self.run_policy(policy)
        return self.report()

    # ---- report -------------------------------------------------------------------------
    def _latest(self, run_dir: Path, best: bool) -> dict | None:
        path = self._eval_info_path(run_dir, best)
        return read_json(path) if path is not None and path.exists() else None

    def results(self) -> dict:
        """What has been measured so far, per policy (incomplete units are left out)."""
        out: dict[str, Any] = {}
        for policy in self.config.policies:
            entry: dict[str, Any] = {}
            multitask = self._latest(self.dir(policy), False)
            if multitask is not None:
                entry["multitask"] = _summary(multitask)
                entry["train_s"] = _train_seconds(self.dir(policy))
            for variant in self.variants(policy):
                seeds = {}
                for seed in self.config.seeds:
                    run_dir = self.dir(policy, seed, variant)
                    path = self._eval_info_path(run_dir, True)
                    if path is not None and path.exists():
                        info = read_json(path)
                        seeds[seed] = {
                            **_summary(info),
                            "best_checkpoint": info["best_checkpoint"],
                            "checkpoints": info["checkpoints"],
                            "train_s": _train_seconds(run_dir),
                            "checkpoints_eval_s": _checkpoints_eval_s(path),
                        }
                if seeds:
                    entry[_report_key(variant)] = {"seeds": seeds, **_mean_se(seeds)}
            out[policy] = entry
        return out

    def included_results(self, results: dict) -> tuple[dict, list[str]]:
        """`results` with the units of the included reports that it lacks, and what came in."""
        merged = {policy: dict(entry) for policy, entry in results.items()}
        taken: list[str] = []
        for path in self.config.include:
            earlier = read_json(Path(path))["results"]
            for policy, entry in merged.items():
                old, units = earlier.get(policy, {}), []
                if "multitask" not in entry and "multitask" in old:
                    entry["multitask"], entry["train_s"] = old["multitask"], old["train_s"]
                    units.append("multitask")
                for variant in self.variants(policy):
                    key = _report_key(variant)
                    seeds = entry.get(key, {}).get("seeds", {})
                    extra = {
                        int(seed): unit
                        for seed, unit in old.get(key, {}).get("seeds", {}).items()
                        if int(seed) in self.config.seeds and int(seed) not in seeds
                    }
                    if extra:
                        seeds = dict(sorted({**seeds, **extra}.items()))
                        entry[key] = {"seeds": seeds, **_mean_se(seeds)}
                        units.append(f"5-shot{_suffix(variant)} seeds {', '.join(map(str, extra))}")
                if units:
                    taken.append(f"{policy}: {'; '.join(units)} ({path})")
        return merged, taken

    def report(self) -> dict:
        results, included = self.included_results(self.results())
        report = {
            "experiment": asdict(self.config),
            "protocol": self.protocol.name,
            "eval": asdict(self.eval),
            "paper": PAPER_ML45,
            "paper_per_task": {"multitask": paper_ml45.MULTITASK, "fewshot": paper_ml45.FEWSHOT},
            "authors_code_reproduction": AUTHORS_CODE_REPRODUCTION,
            "results": results,
            "included": included,
        }
        atomic_write_text(self.out / "report.json", json.dumps(report, indent=2) + "\n")
        atomic_write_text(self.out / "report.md", report_markdown(report))
        if any(results.values()):
            figure(results, self.out / "ml45.png")
        _log(f"report: {self.out / 'report.md'}")
        return report


def _suffix(variant: str) -> str:
    """Folder and report-key suffix of a few-shot variant ("" for the default)."""
    return "" if variant == "default" else f"-{variant}"


def _report_key(variant: str) -> str:
    """Where a few-shot variant's seeds sit in a policy's results ("fewshot" for the default)."""
    return f"fewshot{_suffix(variant)}"


def _summary(info: dict) -> dict:
    return {
        "mean": info["overall"]["mean_task_pc_success"],
        "per_task": success_per_task(info),
        "eval_s": info["overall"].get("eval_s"),
    }


def _mean_se(seeds: dict) -> dict:
    values = [s["mean"] for s in seeds.values()]
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return {"mean": round(float(np.mean(values)), 2), "se": None if se is None else round(se, 2)}


def _train_seconds(run_dir: Path) -> dict[str, float]:
    run = pipeline.load_run_config(run_dir)
    return {s: round(pipeline.last_metrics(run_dir, s)["time_s"], 1) for s in run.stages}


def _checkpoints_eval_s(best_info: Path) -> float:
    """Seconds of every checkpoint's evaluation beside a best-checkpoint eval_info.json."""
    infos = (best_info.parent / "checkpoints").glob("*/eval_info.json")
    return round(sum(read_json(i)["overall"]["eval_s"] for i in infos), 1)


def _cell(value: float | None, se: float | None = None) -> str:
    if value is None:
        return "–"
    return f"{value:.1f} ± {se:.1f}" if se is not None else f"{value:.1f}"


def report_markdown(report: dict) -> str:
    results, paper = report["results"], report["paper"]
    e = report["experiment"]
    lines = [
        "# ML45: multitask and 5-shot",
        "",
        f"Protocol `{report['protocol']}`, preset `{e['preset']}`, budget `{e['budget']}`"
        + (
            f" ({e['pretrain_steps']} pretraining and {e['finetune_steps']} fine-tuning "
            "gradient steps per policy, AdamW 1e-3, warmup 100, clip 1.0: not the paper's "
            "epochs)"
            if e["budget"] == "cpu"
            else " (the protocol's epochs and optimizer)"
        )
        + f"; {report['eval']['episodes']} episodes per task, evaluation seed "
        f"{report['eval']['seed']} (layouts not in the demos); 5-shot: best of 10 "
        f"checkpoints, mean ± standard error over seeds {e['seeds']}. MetaWorld v3.",
        "",
        "| policy | multitask % | paper | 5-shot % | paper |",
        "|---|---|---|---|---|",
    ]
    for policy, r in results.items():
        few = r.get("fewshot", {})
        p_multi, p_few = paper.get(policy, (None, None))
        lines.append(
            f"| {policy} | {_cell(r.get('multitask', {}).get('mean'))} | {_cell(p_multi)} | "
            f"{_cell(few.get('mean'), few.get('se'))} | {_cell(p_few)} |"
        )
    quest = results.get("quest", {})
    variants = {_report_key(v): v for v in FEWSHOT_VARIANTS}
    if any(k in quest for k in variants if k != "fewshot"):
        lines += [
            "",
            "QueST's few-shot variants (the same pretrained QueST; the setting changed):",
            "",
            "| variant | seeds | 5-shot % |",
            "|---|---|---|",
        ]
        for key in [k for k in variants if k in quest]:
            settings = FEWSHOT_VARIANTS[variants[key]]
            label = ", ".join(f"{k} = {v}" for k, v in settings.items()) or "the protocol's"
            r = quest[key]
            lines.append(f"| {label} | {len(r['seeds'])} | {_cell(r['mean'], r['se'])} |")
    lines += ["", *wall_clock_table(results, len(e["seeds"]))]
    if report.get("included"):
        lines += ["", "Units taken from earlier reports (their run folders are not in this one):"]
        lines += [f"- {unit}" for unit in report["included"]]
    repro = report["authors_code_reproduction"]["quest"]
    lines += [
        "",
        f"The public reproduction of the authors' code (their issue #27): {repro[0]} % "
        f"multitask, {repro[1]} % 5-shot. The paper's numbers are the means of its appendix "
        "tables (per task below; images, MetaWorld v2, 5 seeds).",
        "",
        "![ML45](ml45.png)",
    ]
    per_task = report["paper_per_task"]
    for policy, r in results.items():
        if "multitask" in r:
            lines += ["", f"## {policy}", "", "| task | multitask % | paper |", "|---|---|---|"]
            for t, v in r["multitask"]["per_task"].items():
                lines.append(
                    f"| {t} | {v:.1f} | {_cell(per_task['multitask'].get(t, {}).get(policy))} |"
                )
            lines.append(f"\nTraining time per stage (s): {r['train_s']}")
        if "fewshot" in r:
            lines += [
                "",
                "| held-out task | 5-shot % per seed | paper (mean ± s.e. over 5 seeds) |",
                "|---|---|---|",
            ]
            seeds = r["fewshot"]["seeds"]
            tasks = next(iter(seeds.values()))["per_task"]
            for task in tasks:
                cells = ", ".join(f"{s['per_task'][task]:.0f}" for s in seeds.values())
                theirs = per_task["fewshot"].get(task, {}).get(policy, [None])
                lines.append(f"| {task} | {cells} | {_cell(*theirs)} |")
    return "\n".join(lines) + "\n"


def wall_clock_table(results: dict, num_seeds: int) -> list[str]:
    """Seconds per unit of each policy's pipeline; the total once all `num_seeds` are done."""
    lines = [
        "Wall clock per unit (s; 5-shot: mean over the seeds done; total: pretraining, "
        "multitask evaluation and every seed's fine-tuning and checkpoint evaluations):",
        "",
        "| policy | pretraining (per stage) | multitask eval | 5-shot fine-tuning "
        "| 10 checkpoint evals | total |",
        "|---|---|---|---|---|---|",
    ]
    for policy, r in results.items():
        if "multitask" not in r:
            continue
        stages = r["train_s"]
        seeds = r.get("fewshot", {}).get("seeds", {})
        tune = [sum(s["train_s"].values()) for s in seeds.values()]
        evals = [s["checkpoints_eval_s"] for s in seeds.values()]
        pretrain = sum(stages.values())
        complete = len(seeds) == num_seeds
        total = pretrain + r["multitask"]["eval_s"] + sum(tune) + sum(evals)
        lines.append(
            f"| {policy} | {pretrain:.0f} ({', '.join(f'{k} {v:.0f}' for k, v in stages.items())})"
            f" | {r['multitask']['eval_s']:.0f} | {_cell(np.mean(tune) if tune else None)} | "
            f"{_cell(np.mean(evals) if evals else None)} | "
            f"{f'{total:.0f} ({total / 3600:.2f} h)' if complete else '–'} |"
        )
    return lines


def figure(results: dict, path: Path) -> None:
    """The paper's two ML45 panels: our bars (standard-error bars over seeds) beside its."""
    plt = pyplot()
    policies = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, (title, key, index) in zip(
        axes, (("Multitask on ML45", "multitask", 0), ("5-shot on ML45", "fewshot", 1)), strict=True
    ):
        ours = [results[p].get(key, {}).get("mean", np.nan) for p in policies]
        errors = [results[p].get(key, {}).get("se") or 0.0 for p in policies]
        paper = [PAPER_ML45.get(p, (None, None))[index] for p in policies]
        x = np.arange(len(policies))
        ax.bar(x - 0.2, ours, 0.4, yerr=errors, capsize=3, label="skillquest (this run)")
        ax.bar(x + 0.2, [np.nan if v is None else v for v in paper], 0.4, alpha=0.5,
               label="paper")  # fmt: skip
        ax.set_xticks(x, policies)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success %")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
