"""What TorchRL's collector costs the training loop: ``train()`` against its floor, collecting with TorchRL's
``Collector`` and with a hand-written loop in its place.

    python benchmarks/loop_floor.py [--epochs 10] [--rounds 2] [--seed 0]

Each round trains a fresh agent for ``--epochs`` epochs of the paper's PyBullet task twice: once as
``train()`` is, once with ``make_collector`` swapped for ``HandWrittenCollector``, which steps the same
envs with the same exploring policy in a plain Python loop and hands over the same whole episodes (the
test checks they are the same, step for step). Everything else, the replay, normalisers, updates and test
episodes, is ``train()``'s own. Each run is measured against its floor as ``train_pybullet.py`` measures it
(the run's updates at the bare update's time, plus the run's own physics). The two alternate round by round,
so drift in the machine's speed hits both. Prints a table and a final JSON line: issue #4 asks for ≤ 1.15×
the floor, and the hand-written row is what the loop costs with no collector framework at all.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import time
from unittest import mock

import numpy as np
import torch
from tensordict import TensorDict
from train_pybullet import Floor, PhysicsClock
from transfer import positive

from envs.pybullet_sim import LeverPyBulletEnv
from envs.task import TaskConfig
from lever_flow.agent import loop
from lever_flow.agent.agent import Agent
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.exploration import explore
from lever_flow.agent.loop import train

COLLECTORS = ("torchrl", "hand-written")


class HandWrittenCollector:
    """A cycle's episodes collected as ``make_collector``'s ``Collector`` collects them: one env per
    episode, reset with seed ``s + i`` after ``set_seed(s)``, one call of the exploring policy per step for
    all envs, a batch of whole episodes [envs, horizon] with the same keys. No TorchRL on the way."""

    def __init__(self, make_env, agent: Agent, collection: CollectorConfig):
        if collection.backend != "local":
            raise ValueError("the hand-written loop collects in this process only")
        self.envs = [make_env() for _ in range(agent.config.episodes_per_cycle)]
        self.agent, self.seeds = agent, [None] * len(self.envs)

    def set_seed(self, seed: int) -> None:
        self.seeds = [seed + i for i in range(len(self.envs))]

    def __iter__(self):
        return self

    def __next__(self) -> TensorDict:
        n, horizon, config = len(self.envs), self.agent.horizon, self.agent.config
        observation = np.empty((n, horizon + 1, self.agent.observation_size), np.float32)
        achieved = np.empty((n, horizon + 1, self.agent.goal_size), np.float32)
        desired = np.empty((n, horizon + 1, self.agent.goal_size), np.float32)
        action = np.empty((n, horizon, self.agent.action_size), np.float32)
        reward = np.empty((n, horizon, 1), np.float32)

        def record(i: int, t: int, obs: dict) -> None:
            observation[i, t], achieved[i, t], desired[i, t] = (
                obs["observation"],
                obs["achieved_goal"],
                obs["desired_goal"],
            )

        for i, env in enumerate(self.envs):
            record(i, 0, env.reset(seed=self.seeds[i])[0])
        self.seeds = [None] * n
        policy = self.agent.policy
        with torch.no_grad():
            for t in range(horizon):
                acting = policy(torch.from_numpy(observation[:, t]), torch.from_numpy(desired[:, t]))
                action[:, t] = explore(acting, config.noise_eps, config.random_eps).numpy()
                for i, env in enumerate(self.envs):
                    obs, reward[i, t], _, _, _ = env.step(action[:, t][i])
                    record(i, t + 1, obs)
        last = torch.zeros(n, horizon, 1, dtype=torch.bool)
        last[:, -1] = True  # fixed horizon: every episode is truncated at its last step, none terminates
        never = torch.zeros_like(last)
        return TensorDict(
            {
                "observation": torch.from_numpy(observation[:, :-1]),
                "achieved_goal": torch.from_numpy(achieved[:, :-1]),
                "desired_goal": torch.from_numpy(desired[:, :-1]),
                "action": torch.from_numpy(action),
                "done": never,
                "terminated": never,
                "truncated": never,
                "next": {
                    "observation": torch.from_numpy(observation[:, 1:]),
                    "achieved_goal": torch.from_numpy(achieved[:, 1:]),
                    "desired_goal": torch.from_numpy(desired[:, 1:]),
                    "reward": torch.from_numpy(reward),
                    "done": last,
                    "terminated": never,
                    "truncated": last,
                },
            },
            batch_size=[n, horizon],
        )

    def shutdown(self) -> None:
        for env in self.envs:
            env.close()


def measure(collector: str, config: AgentConfig) -> dict:
    """One training run of ``config`` with ``collector``, its wall time and its floor."""
    make_env = functools.partial(LeverPyBulletEnv, TaskConfig())
    clock, floor = PhysicsClock(make_env), Floor(config)
    swap = (
        mock.patch.object(loop, "make_collector", HandWrittenCollector)
        if collector == "hand-written"
        else contextlib.nullcontext()
    )
    with swap:
        start = time.perf_counter()
        result = train(clock, config, on_epoch=floor, progress=False)
        wall = time.perf_counter() - start - floor.seconds
    floor.close()
    agent = result.agent
    steps = agent.env_steps + config.epochs * config.test_episodes * agent.horizon
    floor_s = floor.total(agent.updates, steps, clock)
    return {
        "collector": collector,
        "wall_s": round(wall, 2),
        "floor_s": round(floor_s, 2),
        "wall_over_floor": round(wall / floor_s, 3),
        "env_steps_per_s": round(float(np.mean([m.env_steps_per_s for m in result.history])), 1),
        "updates_per_s": round(float(np.mean([m.updates_per_s for m in result.history])), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=positive, default=10)
    parser.add_argument("--rounds", type=positive, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = AgentConfig(epochs=args.epochs, seed=args.seed)

    runs = []
    for round_ in range(args.rounds):
        for collector in COLLECTORS:
            run = {"round": round_, **measure(collector, config)}
            runs.append(run)
            print(
                f"round {round_} {collector}: {run['wall_s']:.1f} s, {run['wall_over_floor']:.2f} x floor",
                flush=True,
            )

    print(f"\n{'collector':<13} {'wall s':>7} {'floor s':>7} {'x floor':>7} {'steps/s':>8} {'updates/s':>9}")
    medians = {}
    for collector in COLLECTORS:
        mine = [r for r in runs if r["collector"] == collector]
        medians[collector] = float(np.median([r["wall_over_floor"] for r in mine]))
        for r in mine:
            print(
                f"{collector:<13} {r['wall_s']:>7.1f} {r['floor_s']:>7.1f} {r['wall_over_floor']:>7.2f} "
                f"{r['env_steps_per_s']:>8.0f} {r['updates_per_s']:>9.1f}"
            )
    torchrl, plain = medians["torchrl"], medians["hand-written"]
    print(
        f"median x floor: torchrl {torchrl:.2f}, hand-written {plain:.2f}; TorchRL's collector costs "
        f"{torchrl - plain:+.2f} of the floor, the rest of the loop {plain - 1:+.2f} (target: 1.15 in all)"
    )
    print(
        json.dumps(
            {
                "benchmark": "loop_floor",
                "epochs": args.epochs,
                "rounds": args.rounds,
                "seed": args.seed,
                "median_wall_over_floor": medians,
                "target_wall_over_floor": 1.15,
                "runs": runs,
            }
        )
    )


if __name__ == "__main__":
    main()
