"""Fault campaign: SIGKILLs at random moments and bad inputs, through the real CLI.

    OMP_NUM_THREADS=1 python benchmarks/fault_campaign.py [--kills 24] [--seed 0] [--out DIR]

1. Kills: `collect`, `train` (tokenizer and prior stages), `finetune` and `eval`, each
   killed at a random moment (again after every resume, until it finishes). Every resumed
   result must equal the uninterrupted one (weights bit for bit, demos and eval_info alike)
   and no process of a killed command may survive it.
2. Bad inputs: each must exit non-zero with a message that names the problem, and leave
   nothing that blocks the corrected command.
Prints a JSON summary; exits 1 if any check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import safetensors.torch

TASKS = "reach,door-open"
TRAIN = ["--tasks", TASKS, "--steps", "tokenizer=30,prior=30", "--batch-size", "16"]
TRAIN += ["--checkpoint-every", "4", "--lr", "1e-3"]
FINETUNE = ["--tasks", "reach", "--demos", "2", "--steps", "20", "--batch-size", "16"]
FINETUNE += ["--checkpoint-every", "3"]
EVAL = ["--episodes", "4", "--envs-per-task", "2", "--seed", "3"]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "skillquest.cli", *args]


def descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    kids = {int(c) for c in f.read().split()}
                found |= kids
                todo += kids
        except FileNotFoundError:
            pass
    return found


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    return time.perf_counter() - start


def run_with_kills(
    command: list[str],
    rng: random.Random,
    duration: float,
    log: list,
    max_kills: int = 3,
    where: Callable[[], str] | None = None,
    stages: dict[str, Callable[[], bool]] | None = None,
) -> int:
    """Run `command`, SIGKILL it at a random moment of its uninterrupted `duration`, rerun
    (the command resumes) until it ends on its own; returns the number of kills. Processes
    of a killed command still alive 2 s later are orphans, recorded in `log`."""
    kills = 0
    while True:
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        delay = rng.uniform(0.2, 0.9) * duration if kills < max_kills else float("inf")
        # A stage to kill in: wait until it has begun, then kill within a second or two.
        begun = rng.choice(list(stages.values())) if stages else None
        family: set[int] = set()
        deadline = time.time() + delay
        while process.poll() is None:
            family |= descendants(process.pid)
            if begun is not None and delay != float("inf") and begun():
                deadline, begun = time.time() + rng.uniform(0.1, 1.5), None
            if time.time() >= deadline and begun is None:
                break
            time.sleep(0.05)
        if process.poll() is not None or delay == float("inf"):
            _, err = process.communicate()
            if process.returncode != 0:
                raise RuntimeError(f"{' '.join(command)} failed: {err.decode()[-2000:]}")
            return kills
        process.send_signal(signal.SIGKILL)
        process.wait()
        kills += 1
        time.sleep(2.0)  # what dies with its parent has had time to
        orphans = sorted(p for p in family if alive(p))
        log.append(
            {
                "command": command[3],
                "during": where() if where else command[3],
                "after_s": round(delay, 2),
                "orphans": orphans,
            }
        )
        for p in orphans:
            os.kill(p, signal.SIGKILL)


def weights(folder: Path) -> dict:
    return safetensors.torch.load_file(folder / "model.safetensors")


def same_weights(a: Path, b: Path) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all((wa[k] == wb[k]).all() for k in wa)


def same_demos(a: Path, b: Path) -> bool:
    for file in sorted(a.glob("*.hdf5")):
        with h5py.File(file) as f, h5py.File(b / file.name) as g:
            for demo in f["data"]:
                for key in ("actions", "obs/obs_gt"):
                    if not np.array_equal(f["data"][demo][key][:], g["data"][demo][key][:]):
                        return False
    return True


def eval_result(run: Path) -> dict:
    pointer = json.loads((run / "eval" / "latest.json").read_text())["folder"]
    info = json.loads((run / "eval" / pointer / "eval_info.json").read_text())
    return {t["task"]: t["pc_success"] for t in info["per_task"]}


def kills_campaign(out: Path, kills_wanted: int, rng: random.Random) -> dict:
    log: list = []
    collect = ["collect", "metaworld", "--tasks", TASKS, "--demos", "6", "--obs-keys", "obs_gt"]
    ref = out / "ref"
    data = str(out / "ref-data")
    train = ["train", "--data", data, *TRAIN]
    finetune = ["finetune", "--from", str(ref), "--data", data, *FINETUNE]
    durations = {  # the uninterrupted references, and how long each takes
        "collect": timed(cli(*collect, "--out", data)),
        "train": timed(cli(*train, "--run", str(ref))),
        "finetune": timed(cli(*finetune, "--run", str(ref) + "-ft")),
        "eval": timed(cli("eval", "--run", str(ref), *EVAL)),
    }
    checks: dict[str, list[bool]] = {c: [] for c in durations}
    total, round_ = 0, 0
    while total < kills_wanted:
        r = out / f"round{round_}"
        command = cli(*collect, "--out", str(r / "data"))
        total += run_with_kills(command, rng, durations["collect"], log)
        checks["collect"].append(same_demos(out / "ref-data", r / "data"))
        run = r / "run"
        command = cli("train", "--data", str(r / "data"), *TRAIN, "--run", str(run), "--resume")
        begun = {
            "tokenizer": lambda run=run: (run / "tokenizer" / "train_config.json").exists(),
            "prior": lambda run=run: (run / "prior" / "train_config.json").exists(),
        }
        stage = lambda run=run: "prior" if (run / "prior").exists() else "tokenizer"  # noqa: E731
        total += run_with_kills(command, rng, durations["train"], log, where=stage, stages=begun)
        checks["train"].append(same_weights(ref / "policy", run / "policy"))
        command = cli("finetune", "--from", str(run), "--data", str(r / "data"), *FINETUNE)
        total += run_with_kills(
            [*command, "--run", str(r / "ft"), "--resume"], rng, durations["finetune"], log
        )
        ft_ref = Path(str(ref) + "-ft")
        checks["finetune"].append(same_weights(ft_ref / "policy", r / "ft" / "policy"))
        command = cli("eval", "--run", str(run), *EVAL)
        total += run_with_kills(command, rng, durations["eval"], log)
        checks["eval"].append(eval_result(run) == eval_result(ref))
        round_ += 1
    return {
        "kills": total,
        "by_command": {c: sum(1 for k in log if k["command"] == c) for c in checks},
        "train_kills_by_stage": {
            s: sum(1 for k in log if k["during"] == s) for s in ("tokenizer", "prior")
        },
        "resumed_equal_uninterrupted": {c: all(v) for c, v in checks.items()},
        "rounds": round_,
        "uninterrupted_s": {c: round(d, 1) for c, d in durations.items()},
        "orphans": [k for k in log if k["orphans"]],
        "kill_times_s": [k["after_s"] for k in log],
    }


def bad_inputs(out: Path) -> list[dict]:
    data = out / "ref-data"
    bad = out / "bad"
    bad.mkdir(exist_ok=True)
    (bad / "reach.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n truncated")
    nan = bad / "nan"
    nan.mkdir(exist_ok=True)
    shutil.copy(data / "reach.hdf5", nan / "reach.hdf5")
    with h5py.File(nan / "reach.hdf5", "a") as f:
        f["data/demo_0/obs/obs_gt"][3, 0] = np.nan
    (bad / "run-json").mkdir(exist_ok=True)
    (bad / "run-json" / "config.json").write_text('{"data_dir": ')
    run = str(bad / "run")
    train = ["train", "--data", str(data), "--tasks", "reach", "--run", run, "--steps", "2"]
    cases = [
        (["train", "--data", str(out / "nowhere"), *train[3:]], "does not exist"),
        ([*train[:4], "pick-plaice", *train[5:]], "unknown MetaWorld task"),
        ([*train, "--obs-keys", "obs_gt,corner9_rgb"], "corner9_rgb"),
        ([*train, "--obs-keys", "robot_state"], "has no ['robot_state']"),
        (["train", "--data", str(bad), *train[3:]], "not a readable HDF5 file"),
        (["train", "--data", str(nan), *train[3:]], "is not finite (first at step 3)"),
        ([*train[:-1], "0"], "--steps"),
        ([*train, "--batch-size", "-4"], "--batch-size"),
        ([*train, "--lr", "0"], "--lr"),
        ([*train[:-2], "--steps", "decoder=1,prior=1"], "unknown stage 'decoder'"),
        ([*train[:-2], "--steps", "tokenizer=1"], "'prior': give its length"),
        ([*train, "--policy-config", "horizon=2"], "unknown config field(s) ['horizon']"),
        ([*train, "--policy-config", "prior_dim=wide"], "expected an integer"),
        ([*train, "--policy", "bc"], "invalid choice: 'bc'"),
        ([*train, "--protocol", "ml46"], "invalid choice: 'ml46'"),
        (["eval", "--run", str(out / "nothing")], "not a skillquest run folder"),
        (["eval", "--run", str(bad / "run-json")], "is not valid JSON"),
        (["eval", "--run", str(out / "ref"), "--episodes", "0"], "--episodes"),
        (
            ["eval", "--run", str(out / "ref"), "--policy-config", "execution_horizon=64"],
            "execution_horizon must be in",
        ),
        (["collect", "metaworld", "--demos", "0", "--out", str(bad / "c")], "--demos"),
        (
            [
                "collect",
                "metaworld",
                "--obs-keys",
                "obs_gt,xyz",
                "--tasks",
                "reach",
                "--out",
                str(bad / "c"),
            ],
            "xyz",
        ),
        (
            [
                "finetune",
                "--from",
                str(out / "nothing"),
                "--data",
                str(data),
                "--tasks",
                "reach",
                "--run",
                str(bad / "ft"),
                "--steps",
                "1",
            ],
            "not a skillquest run folder",
        ),
    ]
    results = []
    for args, expected in cases:
        done = subprocess.run(cli(*args), capture_output=True, text=True)
        results.append(
            {
                "args": args,
                "exit": done.returncode,
                "named": expected in done.stderr,
                "message": done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "",
            }
        )
    corrected = subprocess.run(cli(*train), capture_output=True, text=True)
    results.append({"args": train, "exit": corrected.returncode, "named": True, "message": ""})
    return results


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kills", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="/tmp/skillquest-faults")
    args = parser.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    summary = kills_campaign(out, args.kills, random.Random(args.seed))
    inputs = bad_inputs(out)
    summary["bad_inputs"] = {
        "cases": len(inputs) - 1,
        "all_refused_clearly": all(r["exit"] != 0 and r["named"] for r in inputs[:-1]),
        "corrected_command_ran": inputs[-1]["exit"] == 0,
        "failures": [r for r in inputs[:-1] if r["exit"] == 0 or not r["named"]],
        "messages": [r["message"] for r in inputs[:-1]],
    }
    print(json.dumps(summary, indent=2))
    ok = (
        all(summary["resumed_equal_uninterrupted"].values())
        and not summary["orphans"]
        and summary["bad_inputs"]["all_refused_clearly"]
        and summary["bad_inputs"]["corrected_command_ran"]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
