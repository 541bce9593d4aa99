"""Sim-to-sim transfer, PyBullet -> MuJoCo: success zero-shot and after fine-tuning, with and without
dynamics randomisation.

    python benchmarks/transfer.py [--seeds 3] [--pretrain-epochs 50] [--eval-episodes 100] [--cache DIR]

For each seed: pretrain in PyBullet as `workflows/paper.yaml`'s ``pretrain`` stage (50 x 30 episodes;
the checkpoint is cached in ``--cache``, named by a hash of the code that trains it, so re-runs of the
same code skip it), measure success in MuJoCo zero-shot, then fine-tune as its ``finetune`` stage
(10 x 30 episodes at lr 8e-4) once without and once with randomisation, and measure again. Every
measurement is the train stage's held-out evaluation (the same seeds, half the episodes from a grasping
start) in MuJoCo without and with randomisation. Target (issue #6): success >= 0.9 after fine-tuning.
Prints a table, what randomisation changes, and a final JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from envs import env_class
from lever_flow.agent.agent import Agent
from lever_flow.agent.checkpoint import fine_tune_agent, load_agent, save_checkpoint
from lever_flow.agent.loop import held_out_seeds, train
from lever_flow.episodes.record import run_episodes, summary
from lever_flow.workflow.loader import load_workflow
from lever_flow.workflow.schema import TrainParams

PAPER = Path(__file__).resolve().parent.parent / "workflows" / "paper.yaml"
EVAL_ENVS = ("nominal", "randomised")  # MuJoCo without / with dynamics randomisation
TARGET = 0.9


def stage_params(stage: str, overrides: list[str]) -> TrainParams:
    """A train stage of the paper workflow, with ``STAGE.key=value`` overrides."""
    return load_workflow(PAPER, [f"{stage}.{o}" for o in overrides]).stage_params(stage)


def env_factory(params: TrainParams, randomised: bool | None = None):
    """The stage's env (as the train stage builds it), optionally with randomisation switched."""
    task = params.task
    if randomised is not None:
        task = dataclasses.replace(
            task, randomization=dataclasses.replace(task.randomization, enabled=randomised)
        )
    return functools.partial(env_class(params.backend), task)


ROOT = PAPER.parent.parent
# what a pretrained agent depends on: a checkpoint made by other code is not reused
PRETRAIN_SOURCES = ("lever_flow/agent/*.py", "envs/*.py", "envs/assets/*", "workflows/paper.yaml")


def code_fingerprint() -> str:
    """8 hex digits of a hash of ``PRETRAIN_SOURCES``' contents."""
    digest = hashlib.sha256()
    for path in sorted(p for pattern in PRETRAIN_SOURCES for p in ROOT.glob(pattern)):
        digest.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:8]


def positive(text: str) -> int:
    """An argparse type: a whole number of at least 1 (0 seeds or epochs would measure nothing)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of at least 1")
    return value


def pretrained_file(seed: int, epochs: int, algorithm: str = "ddpg") -> str:
    """A pretrained agent's file in the cache (``train_pybullet.py --save`` writes the same), named by
    the code that made it."""
    algorithm = "" if algorithm == "ddpg" else "_" + algorithm
    return f"pretrain_seed{seed}_epochs{epochs}{algorithm}_{code_fingerprint()}.pt"


def pretrained(seed: int, epochs: int, cache: Path) -> tuple[Path, float]:
    """The seed's pretrained checkpoint (cached) and the seconds it took to train (0 when cached)."""
    path = cache / pretrained_file(seed, epochs)
    if path.is_file():
        return path, 0.0
    params = stage_params("pretrain", [f"agent.seed={seed}", f"agent.epochs={epochs}"])
    print(f"seed {seed}: no {path} made by this code; pretraining", file=sys.stderr)
    start = time.perf_counter()
    result = train(env_factory(params), params.agent, progress=True)
    cache.mkdir(parents=True, exist_ok=True)
    save_checkpoint(result.agent, path, include_replay=True)
    return path, time.perf_counter() - start


def held_out(agent: Agent, finetune: TrainParams, episodes: int) -> dict[str, dict[str, float]]:
    """Success and final error of ``agent`` on the held-out episodes in MuJoCo, nominal and randomised."""
    seeds = held_out_seeds(finetune.agent.seed, episodes)
    out = {}
    for name in EVAL_ENVS:
        with contextlib.closing(env_factory(finetune, name == "randomised")()) as env:
            out[name] = summary(run_episodes(env, agent.state_policy(), seeds))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=positive, default=3)
    parser.add_argument("--pretrain-epochs", type=positive, default=50, help="of 30 episodes (the paper: 50)")
    parser.add_argument("--finetune-epochs", type=positive, default=None, help="[default: paper.yaml's, 10]")
    parser.add_argument("--eval-episodes", type=positive, default=100)
    parser.add_argument("--cache", type=Path, default=Path("benchmarks/.cache/transfer"))
    args = parser.parse_args()

    runs = []
    for seed in range(args.seeds):
        checkpoint, pretrain_s = pretrained(seed, args.pretrain_epochs, args.cache)
        overrides = [f"agent.seed={seed}"]
        if args.finetune_epochs is not None:
            overrides.append(f"agent.epochs={args.finetune_epochs}")
        finetune = stage_params("finetune", overrides)
        with contextlib.closing(env_factory(finetune)()) as env:
            pretrained_agent = load_agent(checkpoint, env)
        results = {"zero-shot": held_out(pretrained_agent, finetune, args.eval_episodes)}
        seconds = {}
        for randomised in (False, True):
            params = stage_params("finetune", [*overrides, f"task.randomization.enabled={randomised}"])
            start = time.perf_counter()
            with contextlib.closing(env_factory(params)()) as env:
                agent = fine_tune_agent(checkpoint, params.agent, env)
            agent = train(env_factory(params), params.agent, agent=agent, progress=False).agent
            name = f"fine-tuned {EVAL_ENVS[randomised]}"
            seconds[name] = round(time.perf_counter() - start, 1)
            results[name] = held_out(agent, params, args.eval_episodes)
        episodes = finetune.agent.epochs * finetune.agent.episodes_per_epoch
        runs.append(
            {
                "seed": seed,
                "pretrain_s": round(pretrain_s, 1),
                "finetune_s": seconds,
                "finetune_episodes": episodes,
                "results": results,
            }
        )
        print(f"seed {seed} done (pretrain {pretrain_s:.0f} s, fine-tune {seconds})", flush=True)

    conditions = list(runs[0]["results"])
    print(f"\n{'policy':<24}" + "".join(f"{f'MuJoCo {e}':>26}" for e in EVAL_ENVS))
    medians: dict[str, dict[str, float]] = {}
    for condition in conditions:
        medians[condition] = {}
        cells = []
        for env in EVAL_ENVS:
            success = [r["results"][condition][env]["success_rate"] for r in runs]
            error = [r["results"][condition][env]["final_error_median"] for r in runs]
            medians[condition][env] = float(np.median(success))
            cells.append(f"{' '.join(f'{s:.2f}' for s in success):>14} ({np.median(error):.3f})")
        print(f"{condition:<24}" + "".join(f"{c:>26}" for c in cells))
    print("cells: success per seed (median final error, rad)")
    for env in EVAL_ENVS:
        change = medians["fine-tuned randomised"][env] - medians["fine-tuned nominal"][env]
        print(f"randomised fine-tuning changes median success in MuJoCo {env} by {change:+.2f}")
    # the target holds when each fine-tuned policy reaches it in the simulator it was fine-tuned in
    own = {f"fine-tuned {e}": medians[f"fine-tuned {e}"][e] for e in EVAL_ENVS}
    print(
        json.dumps(
            {
                "benchmark": "transfer",
                "pretrain_epochs": args.pretrain_epochs,
                "finetune_episodes": runs[0]["finetune_episodes"],
                "eval_episodes": args.eval_episodes,
                "median_success": medians,
                "target": {"finetuned_success": TARGET, "met": all(v >= TARGET for v in own.values())},
                "runs": runs,
            }
        )
    )


if __name__ == "__main__":
    main()
