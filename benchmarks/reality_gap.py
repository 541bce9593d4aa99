"""The reality gap: policies on arms they never trained on (the reality profiles of envs/reality.py), in
MuJoCo, fast and not in real time.

    python benchmarks/reality_gap.py --policy make_run=RUN_ID [--policy NAME/SEED=SOURCE ...]
                                     [--profiles nominal,worn] [--episodes 100] [--action-gains 1.4,0.8]
                                     [--tracking-uri URI]

SOURCE is a train stage's run in the store (the policy it logged, as a deploy loads it) or a policy or
checkpoint file. A NAME/SEED policy is one seed of the row NAME: the summary gives each row's median over its
seeds. Every policy meets the same held-out episodes (those of a train stage with seed 0: half start at home,
half grasping, the lever placed and the angles drawn as in training) and the paper's five test episodes, on
each profile. The profiles' randomisation is off: the profile is the arm.

One table of policy x profile: held-out success with its 95 % interval (Wilson), split by start, how the
failures failed (the lever never within the threshold, or within it and then left), and the paper's five
solved; then each row's median held-out per profile, and a final JSON line. ``--action-gains`` adds, for
each policy, rows of the same policy with its joint actions scaled by each gain (clipped to [-1, 1]): how
far a policy of one fixed gain is from each arm, a probe of what a policy that infers the arm would need.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.reality import PROFILES, profile
from envs.task import PAPER_TEST_EPISODES, TaskConfig
from lever_flow import tracking
from lever_flow.agent.checkpoint import load_policy
from lever_flow.agent.loop import held_out_seeds
from lever_flow.episodes.record import run_episode, run_episodes, summary
from lever_flow.workflow import artefacts, registry

TARGET = 0.95  # issue #32: held-out on every profile, median of 3 seeds


def load(source: str, workdir: str):
    """A policy from a policy or checkpoint file, or from a train run's logged model."""
    if Path(source).is_file():
        return load_policy(source)
    return registry.load_registered_policy(f"runs:/{source}/{artefacts.POLICY_MODEL}", workdir)


class ScaledJoints(torch.nn.Module):
    """``policy`` with its joint actions times ``gain``, clipped to the action range; the gripper's command,
    the last action (``envs.task.ACTION_NAMES``), is left as it is."""

    def __init__(self, policy: torch.nn.Module, gain: float):
        super().__init__()
        self.policy, self.gain = policy, gain
        self.history_size = getattr(policy, "history_size", 0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        action = self.policy(state).clone()
        action[..., :-1] = (action[..., :-1] * self.gain).clamp(-1.0, 1.0)
        return action


def measure(policy, reality, episodes: int) -> dict:
    """Held-out success on ``reality`` and the paper's five, as a train stage scores a policy."""
    env = LeverMuJoCoEnv(TaskConfig(), reality=reality)
    try:
        held_out = summary(run_episodes(env, policy, held_out_seeds(0, episodes)))
        paper = [run_episode(env, policy, seed=i, options=o) for i, o in enumerate(PAPER_TEST_EPISODES)]
    finally:
        env.close()
    return {
        "held_out": held_out["success_rate"],
        "low": held_out["success_rate_ci95_low"],
        "high": held_out["success_rate_ci95_high"],
        "home": held_out.get("success_rate_home", float("nan")),
        "grasp": held_out.get("success_rate_grasp", float("nan")),
        "never_reached": 1.0 - held_out["reached_rate"],
        "reached_left": held_out["reached_rate"] - held_out["success_rate"],
        "paper": sum(r.success for r in paper),
    }


def runs(policies: list[tuple[str, str]], gains: list[float], workdir: str):
    """(row name, source, policy) for each policy, then for each of its probes of a fixed action gain."""
    for name, source in policies:
        policy = load(source, workdir)
        yield name, source, policy
        for gain in gains:
            row, _, seed = name.partition("/")
            yield f"{row} x{gain:g}" + (f"/{seed}" if seed else ""), source, ScaledJoints(policy, gain)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", required=True, metavar="NAME=SOURCE")
    parser.add_argument("--profiles", default=",".join(PROFILES), help="comma-separated (default: all)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--action-gains", default="", help="comma-separated gains (probe rows, see above)")
    parser.add_argument("--tracking-uri", default=None)
    args = parser.parse_args()
    try:
        realities = [profile(name.strip()) for name in args.profiles.split(",")]
        policies = [tuple(item.split("=", 1)) for item in args.policy]
        if any(len(p) != 2 for p in policies):
            raise ValueError("--policy takes NAME=SOURCE")
        gains = [float(g) for g in args.action_gains.split(",") if g.strip()]
        if not all(0 < g <= 3 for g in gains):
            raise ValueError(f"--action-gains {args.action_gains}: each must be in (0, 3]")
    except ValueError as error:
        sys.exit(f"error: {error}")
    tracking.configure(args.tracking_uri, existing=True)
    cells = []
    print(f"{'policy':22s} {'profile':14s} held-out  95 % interval  home grasp  never  left paper's 5    s")
    with tempfile.TemporaryDirectory() as workdir:
        for name, source, policy in runs(policies, gains, workdir):
            for reality in realities:
                start = time.perf_counter()
                cell = {
                    "policy": name,
                    "source": source,
                    "profile": reality.name,
                    **measure(policy, reality, args.episodes),
                }
                cells.append(cell)
                interval = f"{cell['low']:.2f}-{cell['high']:.2f}"
                print(
                    f"{name:22s} {reality.name:14s} {cell['held_out']:8.2f}  {interval}      "
                    f"{cell['home']:4.2f} {cell['grasp']:5.2f}   {cell['never_reached']:4.2f}  "
                    f"{cell['reached_left']:4.2f}       {cell['paper']}/5 "
                    f"{time.perf_counter() - start:5.0f}",
                    flush=True,
                )
    rows = sorted({c["policy"].split("/")[0] for c in cells})
    print()
    print(f"{'row (median of seeds)':22s} " + " ".join(f"{r.name[:12]:>12s}" for r in realities))
    medians = {}
    for row in rows:
        medians[row] = {
            r.name: statistics.median(
                c["held_out"] for c in cells if c["policy"].split("/")[0] == row and c["profile"] == r.name
            )
            for r in realities
        }
        print(f"{row:22s} " + " ".join(f"{medians[row][r.name]:12.2f}" for r in realities))
    print(
        json.dumps(
            {
                "benchmark": "reality_gap",
                "episodes": args.episodes,
                "target": TARGET,
                "cells": cells,
                "medians": medians,
            }
        )
    )


if __name__ == "__main__":
    main()
