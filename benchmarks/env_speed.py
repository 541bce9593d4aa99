"""Env speed against the bare physics it steps, for PyBullet and MuJoCo in one run.

    python benchmarks/env_speed.py [--steps 2000] [--rounds 7] [--seed 0] [--backend pybullet mujoco]

For each back-end: run the env with random actions (half the episodes from a grasping start, as in
training), recording every reset and joint command it sends to its simulator; then replay exactly those
calls on the bare back-end (``sim.step``: the servo targets and the physics substeps, i.e.
``stepSimulation`` x12 or ``mj_step`` x25 — no observations, rewards or task logic). Rounds alternate
env and replay so that drift in the machine's speed hits both alike; figures are medians over rounds.
The env's overhead is what it costs beyond that physics. Target (issues #2, #3): overhead <= 25%.
Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.pybullet_sim import LeverPyBulletEnv

BACKENDS = {"pybullet": LeverPyBulletEnv, "mujoco": LeverMuJoCoEnv}
TARGET_OVERHEAD = 0.25


def run_env(env, steps: int, seed: int) -> tuple[float, list]:
    """Wall time of ``steps`` env steps (resets included) and the simulator calls they made."""
    sim = env.sim
    bare_reset, bare_step = sim.reset, sim.step
    script = []

    def recorded_reset(*args):
        script.append((bare_reset, args))
        bare_reset(*args)

    def recorded_step(*args):
        script.append((bare_step, args))
        bare_step(*args)

    sim.reset, sim.step = recorded_reset, recorded_step
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 4)).astype(np.float32)
    episode = 0
    start = time.perf_counter()
    env.reset(seed=seed, options={"start": "grasp"})
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode, options={"start": "grasp" if episode % 2 == 0 else "home"})
    elapsed = time.perf_counter() - start
    del sim.reset, sim.step  # back to the class's own methods
    return elapsed, script


def run_raw(script: list) -> float:
    """Wall time of the same simulator calls made directly."""
    start = time.perf_counter()
    for call, args in script:
        call(*args)
    return time.perf_counter() - start


def measure(name: str, steps: int, rounds: int, seed: int) -> dict:
    env = BACKENDS[name]()
    substeps = env.sim.substeps
    run_env(env, 200, seed)  # warm-up
    pairs = []
    for r in range(rounds):
        env_time, script = run_env(env, steps, seed + 1000 * r)
        pairs.append((env_time, run_raw(script)))
    env.close()
    env_time, raw_time = (float(np.median(column)) for column in zip(*pairs))
    return {
        "backend": name,
        "substeps_per_step": substeps,
        "env_steps_per_s": round(steps / env_time, 1),
        "raw_steps_per_s": round(steps / raw_time, 1),
        "raw_physics_substeps_per_s": round(steps * substeps / raw_time, 1),
        "overhead": round(float(np.median([e / r - 1 for e, r in pairs])), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="env steps per round")
    parser.add_argument("--rounds", type=int, default=7, help="env/replay pairs, alternated against drift")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", nargs="+", choices=sorted(BACKENDS), default=["pybullet", "mujoco"])
    args = parser.parse_args()

    results = [measure(name, args.steps, args.rounds, args.seed) for name in args.backend]
    print(
        f"{'backend':<10} {'substeps':>8} {'env steps/s':>12} {'bare steps/s':>13} "
        f"{'physics substeps/s':>19} {'overhead':>9}"
    )
    for r in results:
        print(
            f"{r['backend']:<10} {r['substeps_per_step']:>8} {r['env_steps_per_s']:>12.1f} "
            f"{r['raw_steps_per_s']:>13.1f} {r['raw_physics_substeps_per_s']:>19.1f} {r['overhead']:>9.1%}"
        )
    summary = {
        "benchmark": "env_speed",
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "target_overhead": TARGET_OVERHEAD,
        "meets_target": all(r["overhead"] <= TARGET_OVERHEAD for r in results),
        "results": results,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
