"""The `skillquest` command: it parses arguments and calls `skillquest.pipeline`.

skillquest demo                                   collect → train → eval, small, CPU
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
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from skillquest.data.language import CLIP_MODEL
from skillquest.evaluate import EvalConfig
from skillquest.policies import POLICIES
from skillquest.train import TrainConfig

if TYPE_CHECKING:
    from skillquest.pipeline import RunConfig


def _add_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data", required=True, help="MetaWorld: <task>.hdf5 files; LIBERO: the datasets folder"
    )
    p.add_argument("--suite", default="metaworld", help="metaworld, or libero_90, libero_10, …")
    p.add_argument(
        "--tasks", required=True, help="MetaWorld: ml45, ml45-test, mt50; LIBERO: all; or a,b,c"
    )
    # --run-dir: the spelling torchrun lets through (it reads --run as its --run-path).
    p.add_argument(
        "--run", "--run-dir", dest="run", required=True, help="run folder to create (or resume)"
    )
    p.add_argument(
        "--obs-keys", default="obs_gt", help="comma-separated (finetune: the pretrained run's)"
    )
    p.add_argument("--image-size", type=int, default=128, help="of camera observations")
    p.add_argument("--demos", type=int, default=None, help="demos per task (default: all)")
    p.add_argument(
        "--demo-indices",
        default=None,
        help="or these demos: i,j,k, or 5shot for the authors' LIBERO subset (1,5,10,20,45)",
    )
    p.add_argument("--text-encoder", default="clip", help="LIBERO instructions: clip or hash")
    p.add_argument("--text-model", default=CLIP_MODEL, help="clip: a hub id or a local folder")
    length = "N for every stage, or STAGE=N,STAGE=N (QueST: tokenizer, prior)"
    p.add_argument("--steps", default=None, help=f"optimizer steps: {length}")
    p.add_argument("--epochs", default=None, help=f"passes over the data: {length}")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup-steps", type=int, default=0, help="linear learning-rate warmup")
    p.add_argument("--grad-clip", type=float, default=100.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=1000)
    p.add_argument(
        "--num-checkpoints", type=int, default=None, help="evenly spaced checkpoints, all kept"
    )
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoints")
    p.add_argument("--mixed-precision", default="no", choices=["no", "bf16", "fp16"])
    p.add_argument(
        "--gradient-accumulation", type=int, default=1, help="micro-batches per step and process"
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
    """Training settings of `stages`; --steps/--epochs may also name other `known` stages
    (those of the other policies of a comparison)."""
    known = known or stages
    steps, epochs = _lengths(args.steps, known), _lengths(args.epochs, known)
    configs = {}
    for stage in stages:
        if (stage in steps) == (stage in epochs):
            raise ValueError(f"stage {stage!r}: give its length with --steps or with --epochs")
        configs[stage] = TrainConfig(
            steps=steps.get(stage, 0),
            epochs=epochs.get(stage),
            batch_size=args.batch_size,
            lr=args.lr,
            warmup_steps=args.warmup_steps,
            grad_clip=args.grad_clip,
            seed=args.seed,
            checkpoint_every=args.checkpoint_every,
            num_checkpoints=args.num_checkpoints,
            mixed_precision=args.mixed_precision,
            gradient_accumulation=args.gradient_accumulation,
        )
    return configs


def _add_eval_args(p: argparse.ArgumentParser, seed_option: str = "--seed") -> None:
    p.add_argument("--episodes", type=int, default=50, help="per task")
    p.add_argument(seed_option, dest="eval_seed", type=int, default=1, help="evaluation seed")
    p.add_argument("--envs-per-task", type=int, default=10)
    p.add_argument("--max-envs", type=int, default=50, help="envs alive at once, all tasks")
    p.add_argument("--videos", type=int, default=0, help="mp4s per task (camera policies)")


def _eval_config(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        episodes=args.episodes,
        seed=args.eval_seed,
        envs_per_task=args.envs_per_task,
        max_envs=args.max_envs,
        videos=args.videos,
    )


def _run_config(args: argparse.Namespace) -> RunConfig:
    """What train, finetune and compare share: the data and the observations."""
    from skillquest.envs.libero import FEWSHOT_DEMOS
    from skillquest.pipeline import RunConfig, resolve_tasks

    indices = args.demo_indices
    if indices == "5shot":
        indices = ",".join(map(str, FEWSHOT_DEMOS))
    return RunConfig(
        data_dir=args.data,
        tasks=resolve_tasks(args.suite, args.tasks),
        suite=args.suite,
        obs_keys=tuple(args.obs_keys.split(",")),
        image_size=args.image_size,
        num_demos=args.demos,
        demo_indices=tuple(int(i) for i in indices.split(",")) if indices else None,
        text_encoder=args.text_encoder,
        text_model=args.text_model,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skillquest", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="collect → train → eval on a few MetaWorld tasks (CPU)")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--data", default="data/metaworld-demo")
    d.add_argument("--episodes", type=int, default=20)

    c = sub.add_parser("collect", help="expert demonstrations")
    c.add_argument("suite", choices=["metaworld"])
    c.add_argument("--tasks", default="ml45", help="ml45, ml45-test, mt50 or a,b,c")
    c.add_argument("--out", default="data/metaworld")
    c.add_argument("--demos", type=int, default=100, help="demos per task")
    c.add_argument("--noise", type=float, default=0.2, help="std of the Gaussian action noise")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--obs-keys", default="obs_gt,robot_state", help="also <camera>_rgb, e.g. corner2_rgb"
    )
    c.add_argument("--image-size", type=int, default=128)
    c.add_argument("--all-episodes", action="store_true", help="keep failed episodes too")
    c.add_argument("--workers", type=int, default=2)

    t = sub.add_parser("train", help="train a policy, every stage in order")
    _add_train_args(t)
    t.add_argument("--policy", default="quest", choices=sorted(POLICIES))
    t.add_argument("--preset", default="small", choices=["small", "paper"])

    f = sub.add_parser("finetune", help="few-shot fine-tuning of a trained run")
    f.add_argument("--from", dest="from_run", required=True, help="the pretrained run folder")
    _add_train_args(f)

    e = sub.add_parser("eval", help="evaluate trained runs on MetaWorld")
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
    e.add_argument(
        "--best-checkpoint",
        action="store_true",
        help="evaluate every checkpoint of the last stage and report the best",
    )

    m = sub.add_parser(
        "compare", help="train and evaluate several policies on the same data and seeds"
    )
    _add_train_args(m)
    m.add_argument("--policies", default=",".join(POLICIES), help="comma-separated")
    m.add_argument("--preset", default="small", choices=["small", "paper"])
    _add_eval_args(m, seed_option="--eval-seed")
    m.add_argument("--latency-repeats", type=int, default=50, help="timed batch-1 chunks")

    args = parser.parse_args(argv)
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
            info = pipeline.demo(args.out, args.data, episodes=args.episodes)
            say(results_table([info]))
        elif args.command == "collect":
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
        elif args.command in ("train", "finetune"):
            run = _run_config(args)
            if args.command == "train":
                stages = _stage_configs(args, POLICIES[args.policy][0].training_stages)
                run = replace(run, policy=args.policy, preset=args.preset, stages=stages)
                pipeline.train(run, args.run, args.resume)
            else:
                stages = _stage_configs(args, ("finetune",))
                run = replace(run, finetune_from=args.from_run, stages=stages)
                pipeline.finetune(run, args.run, args.resume)
            say(f"policy saved to {Path(args.run) / 'policy'}")
        elif args.command == "eval":
            config = _eval_config(args)
            evaluate = (
                pipeline.evaluate_checkpoints if args.best_checkpoint else pipeline.evaluate_run
            )
            infos = []
            for r in args.run:
                suite = pipeline.load_run_config(r).suite
                tasks = pipeline.resolve_tasks(suite, args.tasks) if args.tasks else None
                infos.append(evaluate(r, config, tasks))
            say(results_table(infos))
            say(
                json.dumps(
                    {r: i["overall"]["pc_success"] for r, i in zip(args.run, infos, strict=True)}
                )
            )
        elif args.command == "compare":
            names = args.policies.split(",")
            unknown = sorted(set(names) - set(POLICIES))
            if unknown:
                raise ValueError(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
            known = tuple(s for n in names for s in POLICIES[n][0].training_stages)
            runs = {
                name: replace(
                    _run_config(args),
                    policy=name,
                    preset=args.preset,
                    stages=_stage_configs(args, POLICIES[name][0].training_stages, known),
                )
                for name in names
            }
            summary = pipeline.compare(
                runs, args.run, _eval_config(args), args.resume, args.latency_repeats
            )
            say((Path(args.run) / "comparison.md").read_text())
            say(json.dumps({n: r["mean_task_pc_success"] for n, r in summary["runs"].items()}))
    except (FileNotFoundError, FileExistsError, KeyError, ValueError) as err:
        print(f"skillquest {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
