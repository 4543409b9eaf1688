"""The `skillquest` command: it parses arguments and calls `skillquest.pipeline`.

skillquest demo                                   collect → train → eval, small, CPU
skillquest protocols [NAME]                       the paper's experiments, value by value
skillquest collect metaworld --tasks ml45 --out data/metaworld
skillquest train --data data/metaworld --tasks ml45 --preset paper --run runs/ml45
skillquest finetune --from runs/ml45 --data data/metaworld --tasks ml45-test --run runs/ml45-5shot
skillquest eval --run runs/ml45 [--run runs/ml45-seed1 ...] --episodes 50
skillquest compare --policies quest,act --data data/metaworld --tasks mt50 --run runs/cmp ...
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

# Only torch-free modules here: `skillquest --help` must not pay for torch.
from skillquest.configs import INFERENCE_PRECISIONS, EvalConfig, TrainConfig
from skillquest.policies import POLICIES
from skillquest.protocols import PROTOCOLS, Protocol, get_protocol
from skillquest.tracking import parse_log_to

if TYPE_CHECKING:
    from skillquest.pipeline import RunConfig


# Options a protocol may set: their built-in values when neither it nor the user gives them.
TRAIN_DEFAULTS: dict[str, Any] = {
    "suite": "metaworld",
    "tasks": None,
    "obs_keys": None,  # obs_gt; LeRobot data: its observation and video features
    "image_size": 128,
    "demos": None,
    "demo_indices": None,
    "steps": None,
    "epochs": None,
    "batch_size": "128",
    "lr": 1e-4,
    "weight_decay": 1e-4,
    "warmup_steps": 0,
    "grad_clip": 100.0,
    "num_checkpoints": None,
    "augmentation": True,
}
NEW_POLICY_DEFAULTS = {**TRAIN_DEFAULTS, "preset": "small"}  # train, compare
EVAL_DEFAULTS: dict[str, Any] = {"episodes": 50, "best_checkpoint": False}
COLLECT_DEFAULTS: dict[str, Any] = {
    "tasks": "ml45",
    "obs_keys": "obs_gt,robot_state",
    "image_size": 128,
    "demos": 100,
    "noise": 0.2,
    "all_episodes": False,
}


def _number(kind: type, minimum: float, strict: bool, says: str) -> Callable[[str], Any]:
    """An argparse type: `kind` of the text, refused unless > (strict) or >= `minimum`."""

    def parse(text: str) -> Any:
        value = kind(text)
        if not (value > minimum if strict else value >= minimum):
            raise argparse.ArgumentTypeError(f"must be {says}, got {text}")
        return value

    return parse


_positive_int = _number(int, 1, False, "a positive integer")
_count = _number(int, 0, False, "0 or more")
_positive_float = _number(float, 0, True, "positive")
_nonnegative_float = _number(float, 0, False, "0 or more")


def _per_stage(text: str) -> str:
    """N, or STAGE=N,STAGE=N with every N a positive integer (stage names are checked
    against the policy later)."""
    for part in text.split(","):
        _positive_int(part.partition("=")[2] if "=" in part else part)
    return text


def _policy_config(items: list[str] | None, policy: str) -> dict[str, Any]:
    """[POLICY:]KEY=VALUE pairs for `policy` (VALUE as JSON, else text; tokenizer.KEY for
    QueST's tokenizer); a POLICY: prefix keeps a pair to that policy of a comparison."""
    fields: dict[str, Any] = {}
    for item in items or ():
        owner, colon, rest = item.partition(":")
        if colon and "=" not in owner:
            if owner != policy:
                continue
            item = rest
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--policy-config {item!r}: expected KEY=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        *parents, name = key.split(".")
        target = fields
        for parent in parents:
            target = target.setdefault(parent, {})
        target[name] = value
    return fields


def _add_protocol_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--protocol",
        default=None,
        choices=sorted(PROTOCOLS),
        help="start from a paper protocol (skillquest protocols); options given override it",
    )


def _log_to(text: str) -> tuple[str, ...]:
    try:
        return parse_log_to(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_log_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--log-to",
        type=_log_to,
        default=(),
        metavar="jsonl,tensorboard,wandb",
        help="where metrics also go: JSONL files always; TensorBoard (<run>/tensorboard) "
        "and/or Weights & Biases (offline without a network: WANDB_MODE=offline)",
    )


def _add_train_args(p: argparse.ArgumentParser) -> None:
    _add_protocol_arg(p)
    _add_log_arg(p)
    p.add_argument(
        "--data",
        required=True,
        help="MetaWorld: <task>.hdf5 files; LIBERO: the datasets folder; LeRobot: the dataset "
        "folder or Hub repo id",
    )
    p.add_argument(
        "--data-format",
        choices=["hdf5", "lerobot"],
        default="hdf5",
        help="hdf5 (MetaWorld, LIBERO; default) or lerobot (a LeRobotDataset v3.0 / v2.1)",
    )
    p.add_argument("--suite", help="metaworld, or libero_90, libero_10, … (default metaworld)")
    p.add_argument(
        "--tasks",
        help="MetaWorld: ml45, ml45-test, mt50; LIBERO: all; or a,b,c; LeRobot: all "
        "(default) or task indices i,j",
    )
    # --run-dir: the spelling torchrun lets through (it reads --run as its --run-path).
    p.add_argument(
        "--run", "--run-dir", dest="run", required=True, help="run folder to create (or resume)"
    )
    p.add_argument(
        "--obs-keys",
        help="comma-separated (default obs_gt; LeRobot: feature names, default every "
        "observation.* and video feature; finetune: the pretrained run's)",
    )
    p.add_argument("--image-size", type=_positive_int, help="of camera images (default 128)")
    p.add_argument("--demos", type=_positive_int, help="demos per task (default: all)")
    p.add_argument(
        "--demo-indices",
        help="or these demos: i,j,k, or 5shot for the authors' LIBERO subset (0,12,24,36,49)",
    )
    p.add_argument("--text-encoder", default="clip", help="LIBERO instructions: clip or hash")
    p.add_argument(
        "--text-model",
        help="clip: a hub id or a local folder (default openai/clip-vit-base-patch32)",
    )
    length = "N for every stage, or STAGE=N,STAGE=N (QueST: tokenizer, prior)"
    p.add_argument("--steps", type=_per_stage, help=f"optimizer steps: {length}")
    p.add_argument("--epochs", type=_per_stage, help=f"passes over the data: {length}")
    p.add_argument("--batch-size", type=_per_stage, help="N, or STAGE=N,... (default 128)")
    p.add_argument("--lr", type=_positive_float, help="peak learning rate (default 1e-4)")
    p.add_argument("--weight-decay", type=_nonnegative_float, help="AdamW (default 1e-4)")
    p.add_argument("--warmup-steps", type=_count, help="linear learning-rate warmup (default 0)")
    p.add_argument("--grad-clip", type=_positive_float, help="gradient-norm clip (default 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=_positive_int, default=1000)
    p.add_argument(
        "--num-checkpoints", type=_positive_int, help="evenly spaced checkpoints, all kept"
    )
    p.add_argument(
        "--no-augmentation",
        dest="augmentation",
        action="store_const",
        const=False,
        help="train on camera images without colour jitter and random shifts",
    )
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoints")
    p.add_argument(
        "--policy-config",
        action="append",
        metavar="KEY=VALUE",
        help="a field of the policy's config over its preset, e.g. execution_horizon=2 or "
        "tokenizer.codebook_size=256; compare: quest:KEY=VALUE for one policy (repeatable)",
    )
    p.add_argument(
        "--mixed-precision",
        default="auto",
        choices=["auto", "no", "bf16", "fp16"],
        help="auto (default): bf16 on CPUs with AMX/AVX-512-bf16 and GPUs with bf16, else fp32",
    )
    p.add_argument(
        "--gradient-accumulation",
        type=_positive_int,
        default=1,
        help="micro-batches per step and process",
    )


def _lengths(spec: str | None, stages: tuple[str, ...]) -> dict[str, int]:
    if spec is None:
        return {}
    if "=" not in spec:
        return dict.fromkeys(stages, int(spec))
    lengths = {}
    for part in spec.split(","):
        stage, _, n = part.partition("=")
        if stage not in stages:
            raise ValueError(f"unknown stage {stage!r}; the stages: {stages}")
        lengths[stage] = int(n)
    return lengths


def _stage_configs(
    args: argparse.Namespace, stages: tuple[str, ...], known: tuple[str, ...] | None = None
) -> dict[str, TrainConfig]:
    """Training settings of `stages`; --steps/--epochs/--batch-size may also name other
    `known` stages (those of the other policies of a comparison)."""
    known = known or stages
    steps, epochs = _lengths(args.steps, known), _lengths(args.epochs, known)
    batch_sizes = _lengths(args.batch_size, known)
    configs = {}
    for stage in stages:
        if (stage in steps) == (stage in epochs):
            raise ValueError(f"stage {stage!r}: give its length with --steps or with --epochs")
        configs[stage] = TrainConfig(
            steps=steps.get(stage, 0),
            epochs=epochs.get(stage),
            batch_size=batch_sizes.get(stage, 128),
            lr=args.lr,
            weight_decay=args.weight_decay,
            warmup_steps=args.warmup_steps,
            grad_clip=args.grad_clip,
            seed=args.seed,
            checkpoint_every=args.checkpoint_every,
            num_checkpoints=args.num_checkpoints,
            mixed_precision=args.mixed_precision,
            gradient_accumulation=args.gradient_accumulation,
            augmentation=args.augmentation,
        )
    return configs


def _stage_spec(values: dict[str, int]) -> str:
    return ",".join(f"{stage}={n}" for stage, n in values.items())


def _protocol_values(protocol: Protocol, command: str, policy: str | None) -> dict[str, Any]:
    """The options `protocol` sets for `command` (and `policy`), in the CLI's spelling."""
    if command == "collect":
        return {
            "tasks": protocol.tasks,
            # obs_gt too: the same files then also serve the state-based variant.
            "obs_keys": ",".join(dict.fromkeys(("obs_gt", *protocol.obs_keys))),
            "image_size": protocol.image_size,
            "demos": protocol.collect_demos,
            "noise": protocol.noise,
            "all_episodes": not protocol.successful_only,
        }
    if command == "eval":
        return {"episodes": protocol.episodes, "best_checkpoint": protocol.report != "final"}
    assert policy is not None
    plans = protocol.stages(policy)
    values: dict[str, Any] = {
        "suite": protocol.suite,
        "tasks": protocol.tasks,
        "obs_keys": ",".join(protocol.obs_keys),
        "image_size": protocol.image_size,
        "demos": protocol.demos,
        "demo_indices": ",".join(map(str, protocol.demo_indices))
        if protocol.demo_indices
        else None,
        "epochs": _stage_spec({s: plan.epochs for s, plan in plans.items()}),
        "batch_size": _stage_spec({s: plan.batch_size for s, plan in plans.items()}),
        "lr": protocol.lr,
        "weight_decay": protocol.weight_decay,
        "warmup_steps": protocol.warmup_steps,
        "grad_clip": protocol.grad_clip,
        "num_checkpoints": protocol.num_checkpoints,
        "augmentation": protocol.augmentation,
    }
    if command in ("train", "compare"):
        values["preset"] = protocol.preset
    if command == "finetune" and policy == "quest":
        values["decoder_loss_weight"] = protocol.decoder_loss_weight
    return values


def _apply_protocol(
    args: argparse.Namespace, command: str, defaults: dict[str, Any], policy: str | None = None
) -> argparse.Namespace:
    """Fill the options not given from the protocol (if any), then from `defaults`, in a
    copy of `args`; returns the copy and the given options that differ from the protocol."""
    args = argparse.Namespace(**vars(args))
    protocol = get_protocol(args.protocol) if getattr(args, "protocol", None) else None
    values = _protocol_values(protocol, command, policy) if protocol else {}
    if values.get("epochs") and args.steps is not None:  # stages given in steps drop epochs
        stages = tuple(protocol.stages(policy)) if policy else ()
        by_steps, epochs = _lengths(args.steps, stages), _lengths(values["epochs"], stages)
        kept = {s: n for s, n in epochs.items() if s not in by_steps}
        values["epochs"] = _stage_spec(kept) if kept else None
    overrides = {}
    for name in {**defaults, **values}:
        given = getattr(args, name, None)
        if given is None:
            setattr(args, name, values.get(name, defaults.get(name)))
        elif name in values and given != values[name]:
            overrides[name] = given
    if getattr(args, "steps", None) is not None and protocol is not None:
        overrides["steps"] = args.steps
    args.overrides = overrides
    return args


def _add_eval_args(p: argparse.ArgumentParser, seed_option: str = "--seed") -> None:
    p.add_argument("--episodes", type=_positive_int, help="per task (default 50)")
    p.add_argument(seed_option, dest="eval_seed", type=int, default=1, help="evaluation seed")
    p.add_argument("--envs-per-task", type=_positive_int, default=10)
    p.add_argument(
        "--max-envs", type=_positive_int, default=50, help="envs alive at once, all tasks"
    )
    p.add_argument("--videos", type=_count, default=0, help="mp4s per task (camera policies)")
    p.add_argument(
        "--env-groups", type=_positive_int, default=1, help="groups of envs stepped in turn"
    )
    p.add_argument(
        "--env-workers",
        type=_count,
        default=EvalConfig.env_workers,
        help="2 (default): two worker processes, each stepping a share of the tasks on its "
        "own core; N: N of them; 1: one worker overlapping the policy's call for the next "
        "group; 0: every env in this process",
    )
    p.add_argument(
        "--windows",
        type=_positive_int,
        default=EvalConfig.windows,
        help="LeRobot runs (no simulator): action error on this many windows per task",
    )
    p.add_argument(
        "--inference-precision",
        choices=INFERENCE_PRECISIONS,
        default="fp32",
        help="weights the policy acts with: fp32 (exact), bf16 or int8 (faster)",
    )


def _eval_config(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        episodes=args.episodes,
        seed=args.eval_seed,
        envs_per_task=args.envs_per_task,
        max_envs=args.max_envs,
        videos=args.videos,
        env_groups=args.env_groups,
        env_workers=args.env_workers,
        inference_precision=args.inference_precision,
        windows=args.windows,
    )


def _run_config(args: argparse.Namespace) -> RunConfig:
    """What train, finetune and compare share: the data and the observations."""
    from skillquest.data.language import CLIP_MODEL
    from skillquest.envs.libero import FEWSHOT_DEMOS
    from skillquest.pipeline import RunConfig, resolve_tasks

    indices = args.demo_indices
    if indices == "5shot":
        indices = ",".join(map(str, FEWSHOT_DEMOS))
    obs_keys = args.obs_keys
    if args.data_format == "lerobot":
        from skillquest.data import lerobot

        every = lerobot.dataset_tasks(args.data)
        if args.tasks in (None, "all"):
            tasks = tuple(every)
        else:
            chosen = [int(i) for i in args.tasks.split(",")]
            if not all(0 <= i < len(every) for i in chosen):
                raise ValueError(f"--tasks: task indices in 0..{len(every) - 1}, got {chosen}")
            tasks = tuple(every[i] for i in chosen)
        if obs_keys is None:
            info = lerobot.read_info(lerobot.resolve_root(args.data))
            obs_keys = ",".join(lerobot.default_obs_features(info))
    elif args.tasks is None:
        raise ValueError("give the tasks (--tasks) or a protocol (--protocol)")
    else:
        tasks = resolve_tasks(args.suite, args.tasks)
    return RunConfig(
        data_dir=args.data,
        tasks=tasks,
        suite=args.suite,
        obs_keys=tuple((obs_keys or "obs_gt").split(",")),
        data_format=args.data_format,
        image_size=args.image_size,
        num_demos=args.demos,
        demo_indices=tuple(int(i) for i in indices.split(",")) if indices else None,
        text_encoder=args.text_encoder,
        text_model=args.text_model or CLIP_MODEL,
        protocol=args.protocol,
        overrides=args.overrides,
    )


def _protocols_text(name: str | None) -> str:
    if name is None:
        width = max(map(len, PROTOCOLS))
        rows = [f"{n:<{width}}  {p.summary}" for n, p in PROTOCOLS.items()]
        return "\n".join([*rows, "", "skillquest protocols NAME: every value and its source"])
    protocol = get_protocol(name)
    lines = [f"{protocol.name}: {protocol.summary}"]
    for f in fields(protocol):
        if f.name in ("name", "summary", "sources", "training"):
            continue
        lines.append(f"  {f.name}: {getattr(protocol, f.name)}")
    lines.append("  training (epochs / batch size per stage):")
    for policy, plans in protocol.training.items():
        stages = ", ".join(f"{s} {p.epochs} / {p.batch_size}" for s, p in plans.items())
        lines.append(f"    {policy}: {stages}")
    lines.append("sources:")
    lines += [f"  {key}: {source}" for key, source in protocol.sources.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skillquest", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="collect → train → eval on a few MetaWorld tasks (CPU)")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--data", default="data/metaworld-demo")
    d.add_argument("--episodes", type=_positive_int, default=50, help="per task")
    d.add_argument("--demos", type=_positive_int, help="collected per task (default 50)")
    d.add_argument("--seed", type=int, default=0, help="training seed")
    d.add_argument("--eval-seed", type=int, default=1, help="MetaWorld layouts of the evaluation")

    pr = sub.add_parser("protocols", help="the paper's protocols, or one protocol's values")
    pr.add_argument("name", nargs="?", choices=sorted(PROTOCOLS))

    c = sub.add_parser("collect", help="expert demonstrations")
    c.add_argument("suite", choices=["metaworld"])
    _add_protocol_arg(c)
    c.add_argument("--tasks", help="ml45 (default), ml45-test, mt50 or a,b,c")
    c.add_argument("--out", default="data/metaworld")
    c.add_argument("--demos", type=_positive_int, help="demos per task (default 100)")
    c.add_argument(
        "--noise", type=_nonnegative_float, help="std of the Gaussian action noise (default 0.2)"
    )
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--obs-keys", help="default obs_gt,robot_state; also <camera>_rgb, e.g. corner4_rgb"
    )
    c.add_argument("--image-size", type=_positive_int, help="default 128")
    c.add_argument(
        "--all-episodes",
        action="store_const",
        const=True,
        help="keep failed episodes too (the authors' protocols do)",
    )
    c.add_argument(
        "--successful-only",
        dest="all_episodes",
        action="store_const",
        const=False,
        help="keep only successful episodes (the default without a protocol)",
    )
    c.add_argument("--workers", type=_positive_int, default=2)

    t = sub.add_parser("train", help="train a policy, every stage in order")
    _add_train_args(t)
    t.add_argument("--policy", default="quest", choices=sorted(POLICIES))
    t.add_argument("--preset", choices=["small", "paper"], help="default small")

    f = sub.add_parser("finetune", help="few-shot fine-tuning of a trained run")
    f.add_argument("--from", dest="from_run", required=True, help="the pretrained run folder")
    _add_train_args(f)
    f.add_argument(
        "--decoder-loss-weight",
        type=_nonnegative_float,
        help="QueST: weight of the decoder's L1 on decoded sampled tokens (0: NLL only)",
    )
    f.add_argument(
        "--freeze-decoder",
        dest="finetune_decoder",
        action="store_const",
        const=False,
        help="QueST: fine-tune the prior only (the paper's few-shot ablation)",
    )

    e = sub.add_parser("eval", help="evaluate trained runs on MetaWorld")
    _add_protocol_arg(e)
    e.add_argument(
        "--run",
        "--run-dir",
        dest="run",
        action="append",
        required=True,
        help="run folder (repeatable)",
    )
    e.add_argument("--tasks", default=None, help="default: the run's tasks")
    _add_eval_args(e)
    _add_log_arg(e)
    e.add_argument(
        "--best-checkpoint",
        action="store_const",
        const=True,
        help="evaluate every checkpoint of the last stage and report the best",
    )
    e.add_argument(
        "--policy-config",
        action="append",
        metavar="KEY=VALUE",
        help="an inference setting of the policy's config, e.g. execution_horizon=2, "
        "greedy=true, top_k=1 (repeatable; the results go to their own folder)",
    )
    e.add_argument(
        "--final-checkpoint",
        dest="best_checkpoint",
        action="store_const",
        const=False,
        help="evaluate the trained policy only (the default without a protocol)",
    )

    m = sub.add_parser(
        "compare", help="train and evaluate several policies on the same data and seeds"
    )
    _add_train_args(m)
    m.add_argument("--policies", default=",".join(POLICIES), help="comma-separated")
    m.add_argument("--preset", choices=["small", "paper"], help="default small")
    _add_eval_args(m, seed_option="--eval-seed")
    m.add_argument("--latency-repeats", type=_positive_int, default=50, help="timed batch-1 chunks")

    a = sub.add_parser(
        "analyze", help="a QueST run's skill space (t-SNE), codebook usage, reconstruction"
    )
    a.add_argument("--run", required=True, help="a QueST run folder")
    a.add_argument("--out", help="default <run>/analysis")
    a.add_argument("--heldout-data", help="demos of held-out tasks (or held-out demos)")
    a.add_argument("--heldout-tasks", help="their tasks, e.g. ml45-test or a,b,c")
    a.add_argument(
        "--max-windows", type=_positive_int, default=20_000, help="windows sampled per dataset"
    )
    a.add_argument(
        "--eval-info",
        help="an eval_info.json whose success per task is set beside the reconstruction "
        "(default: the run's newest evaluation)",
    )

    pl = sub.add_parser("plot", help="training curves and success per task of runs, overlaid")
    pl.add_argument("--run", action="append", required=True, help="run folder (repeatable)")
    pl.add_argument("--out", help="default <first run>/plots")

    pu = sub.add_parser("push", help="a trained run to the Hugging Face Hub, with a model card")
    pu.add_argument("--run", required=True, help="a trained run folder")
    pu.add_argument("--repo-id", required=True, help="owner/name of the Hub model repo")
    pu.add_argument("--private", action="store_true", help="create the repo private")
    pu.add_argument(
        "--local-dir", help="write the repo's files into this folder instead of uploading"
    )

    r = sub.add_parser(
        "reproduce", help="a paper experiment end to end: collect, train, fine-tune, evaluate"
    )
    r.add_argument("experiment", choices=["ml45"])
    r.add_argument(
        "--protocol",
        default="metaworld-ml45-state",
        choices=["metaworld-ml45-state", "metaworld-ml45"],
        help="state observations (CPU, default) or the paper's camera images (GPU)",
    )
    r.add_argument("--policies", default=",".join(POLICIES), help="comma-separated")
    r.add_argument("--out", default="runs/ml45")
    r.add_argument("--data", help="default data/<protocol>")
    r.add_argument("--preset", choices=["small", "paper"], default="small")
    r.add_argument(
        "--budget",
        choices=["cpu", "paper"],
        default="cpu",
        help="cpu: equal gradient steps for every policy, the CPU recipe; paper: the "
        "protocol's epochs and optimizer",
    )
    r.add_argument("--pretrain-steps", type=_positive_int, default=10_000)
    r.add_argument("--finetune-steps", type=_positive_int, default=1_000)
    r.add_argument("--seeds", default="0,1,2", help="few-shot fine-tuning seeds")
    r.add_argument(
        "--variants",
        help="QueST's few-shot variants to run, of default,frozen-decoder,decoder-loss-10 "
        "(default: all three; the other policies run only the default)",
    )
    r.add_argument("--episodes", type=_positive_int, help="per task (default: the protocol's)")
    r.add_argument("--eval-seed", type=int, default=1)
    r.add_argument("--max-steps", type=_positive_int, help="per episode (default 500)")
    r.add_argument("--env-workers", type=_count, default=EvalConfig.env_workers, help="as for eval")
    r.add_argument("--tasks", help="other training tasks than ML45's (a quick check)")
    r.add_argument("--heldout-tasks", help="other held-out tasks than ML45's five")
    r.add_argument("--demos", type=_positive_int, help="collected per task (default 100)")
    r.add_argument("--report-only", action="store_true", help="write the report of what exists")
    r.add_argument(
        "--include",
        action="append",
        default=[],
        metavar="REPORT_JSON",
        help="an earlier report.json whose units this run folder lacks (e.g. measured on "
        "another machine); repeatable; the run folder's own units win",
    )

    args = parser.parse_args(argv)
    if args.command == "protocols":
        print(_protocols_text(args.name))
        return 0
    # Imported here so that `skillquest --help` stays instant.
    from skillquest import pipeline
    from skillquest.data.collect import CollectConfig, collect
    from skillquest.envs.metaworld import task_set
    from skillquest.evaluate import results_table
    from skillquest.train import process_state

    # Joins the process group when started by `accelerate launch`; only the main process prints.
    main_process = process_state().is_main_process
    say = print if main_process else lambda *_: None
    try:
        if args.command == "demo":
            from skillquest.experiments.demo import DEMOS, demo

            info = demo(
                args.out,
                args.data,
                num_demos=args.demos or DEMOS,
                episodes=args.episodes,
                seed=args.seed,
                eval_seed=args.eval_seed,
            )
            say(results_table([info]))
        elif args.command == "collect":
            args = _apply_protocol(args, "collect", COLLECT_DEFAULTS)
            files = collect(
                CollectConfig(
                    tasks=tuple(task_set(args.tasks)),
                    out_dir=args.out,
                    num_demos=args.demos,
                    noise=args.noise,
                    seed=args.seed,
                    obs_keys=tuple(args.obs_keys.split(",")),
                    image_size=args.image_size,
                    successful_only=not args.all_episodes,
                    workers=args.workers,
                )
            )
            say(f"{len(files)} task files in {args.out}")
        elif args.command == "train":
            args = _apply_protocol(args, "train", NEW_POLICY_DEFAULTS, args.policy)
            stages = _stage_configs(args, POLICIES[args.policy][0].training_stages)
            run = replace(
                _run_config(args),
                policy=args.policy,
                preset=args.preset,
                stages=stages,
                policy_config=_policy_config(args.policy_config, args.policy),
            )
            pipeline.train(run, args.run, args.resume, args.log_to)
            say(f"policy saved to {Path(args.run) / 'policy'}")
        elif args.command == "finetune":
            policy = pipeline.load_run_config(args.from_run).policy
            defaults = {**TRAIN_DEFAULTS, "decoder_loss_weight": None}
            args = _apply_protocol(args, "finetune", defaults, policy)
            stages = _stage_configs(args, (POLICIES[policy][0].finetune_stage,))
            run = replace(
                _run_config(args),
                finetune_from=args.from_run,
                stages=stages,
                decoder_loss_weight=args.decoder_loss_weight,
                finetune_decoder=args.finetune_decoder,
            )
            pipeline.finetune(run, args.run, args.resume, args.log_to)
            say(f"policy saved to {Path(args.run) / 'policy'}")
        elif args.command == "eval":
            infos = []
            for r in args.run:
                saved = pipeline.load_run_config(r)
                # A run started from a protocol is evaluated as that protocol says.
                run_args = argparse.Namespace(**vars(args))
                run_args.protocol = args.protocol or saved.protocol
                run_args = _apply_protocol(run_args, "eval", EVAL_DEFAULTS)
                evaluate = (
                    pipeline.evaluate_checkpoints
                    if run_args.best_checkpoint
                    else pipeline.evaluate_run
                )
                tasks = pipeline.resolve_tasks(saved.suite, args.tasks) if args.tasks else None
                settings = _policy_config(args.policy_config, saved.policy)
                infos.append(
                    evaluate(r, _eval_config(run_args), tasks, settings, log_to=args.log_to)
                )
            if any(i.get("mode") == "offline" for i in infos):  # data without a simulator
                from skillquest.evaluate import errors_table

                for r, info in zip(args.run, infos, strict=True):
                    say(f"{r}:\n{errors_table(info)}")
                say(json.dumps({r: i["overall"] for r, i in zip(args.run, infos, strict=True)}))
            else:
                say(results_table(infos))
                overall = {
                    r: i["overall"]["pc_success"] for r, i in zip(args.run, infos, strict=True)
                }
                say(json.dumps(overall))
        elif args.command == "reproduce":
            from skillquest.experiments.ml45 import ML45, ML45Config

            experiment = ML45(
                ML45Config(
                    out=args.out,
                    protocol=args.protocol,
                    policies=tuple(args.policies.split(",")),
                    data_dir=args.data,
                    preset=args.preset,
                    budget=args.budget,
                    pretrain_steps=args.pretrain_steps,
                    finetune_steps=args.finetune_steps,
                    seeds=tuple(int(s) for s in args.seeds.split(",")),
                    **({"variants": tuple(args.variants.split(","))} if args.variants else {}),
                    episodes=args.episodes,
                    eval_seed=args.eval_seed,
                    max_steps=args.max_steps,
                    env_workers=args.env_workers,
                    tasks=args.tasks,
                    heldout_tasks=args.heldout_tasks,
                    demos=args.demos,
                    include=tuple(args.include),
                )
            )
            experiment.report() if args.report_only else experiment.run()
            say((Path(args.out) / "report.md").read_text())
        elif args.command == "push":
            from skillquest import hub

            if args.local_dir:
                say(hub.hub_folder(args.run, args.local_dir, args.repo_id))
            else:
                say(hub.push(args.run, args.repo_id, args.private))
        elif args.command == "plot":
            from skillquest.analysis.curves import plot_runs

            for path in plot_runs(args.run, args.out or Path(args.run[0]) / "plots"):
                say(path)
        elif args.command == "analyze":
            from skillquest.analysis.skills import analyze_run

            heldout = tuple(task_set(args.heldout_tasks)) if args.heldout_tasks else None
            out = args.out or Path(args.run) / "analysis"
            analyze_run(args.run, out, args.heldout_data, heldout, args.max_windows, args.eval_info)
            say((Path(out) / "summary.md").read_text())
        elif args.command == "compare":
            names = args.policies.split(",")
            unknown = sorted(set(names) - set(POLICIES))
            if unknown:
                raise ValueError(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
            known = tuple(s for n in names for s in POLICIES[n][0].training_stages)
            runs = {}
            for name in names:
                own = _apply_protocol(args, "compare", NEW_POLICY_DEFAULTS, name)
                runs[name] = replace(
                    _run_config(own),
                    policy=name,
                    preset=own.preset,
                    stages=_stage_configs(own, POLICIES[name][0].training_stages, known),
                    policy_config=_policy_config(args.policy_config, name),
                )
            args = _apply_protocol(args, "eval", EVAL_DEFAULTS)
            from skillquest.experiments.compare import compare

            summary = compare(
                runs, args.run, _eval_config(args), args.resume, args.latency_repeats, args.log_to
            )
            say((Path(args.run) / "comparison.md").read_text())
            say(json.dumps({n: r["mean_task_pc_success"] for n, r in summary["runs"].items()}))
    except (
        FileNotFoundError,
        FileExistsError,
        KeyError,
        ValueError,
        ArithmeticError,
        ImportError,
    ) as err:
        print(f"skillquest {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
