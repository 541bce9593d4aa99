"""Env speed against the bare physics it steps: PyBullet env steps/s next to raw stepSimulation.

    python benchmarks/env_speed.py [--steps 2000] [--rounds 5] [--seed 0]

Runs the env with random actions (half the episodes from a grasping start, as in training), timing the
time spent inside ``stepSimulation`` as well; then, in the same process, replays the same trajectory
through bare pybullet calls (the motor commands and the substeps of each step). The env's overhead is what it
costs beyond that physics.
Target (issue #2): overhead <= 25%. Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from envs.pybullet_sim import LeverPyBulletEnv, pybullet


def run_env(env: LeverPyBulletEnv, steps: int, seed: int) -> tuple[float, float, list]:
    """Wall time of ``steps`` env steps (resets included), the part of it inside stepSimulation, and the
    trajectory's resets and joint targets so that the bare physics can replay it."""
    sim = env.sim
    bare_step, bare_reset, bare_sim_step = pybullet.stepSimulation, sim.reset, sim.step
    physics, script = 0.0, []

    def timed_step(physicsClientId):
        nonlocal physics
        t = time.perf_counter()
        bare_step(physicsClientId=physicsClientId)
        physics += time.perf_counter() - t

    def recorded_reset(*args):
        script.append(("reset", args))
        bare_reset(*args)

    def recorded_step(arm_targets, gripper_target):
        script.append(("step", [*map(float, arm_targets), float(gripper_target), float(gripper_target)]))
        bare_sim_step(arm_targets, gripper_target)

    pybullet.stepSimulation, sim.reset, sim.step = timed_step, recorded_reset, recorded_step
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 4)).astype(np.float32)
    episode = 0
    start = time.perf_counter()
    env.reset(seed=seed, options={"start": "grasp"})
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode, options={"start": "grasp" if episode % 2 == 0 else "home"})
    total = time.perf_counter() - start
    pybullet.stepSimulation, sim.reset, sim.step = bare_step, bare_reset, bare_sim_step
    return total, physics, script


def run_raw(env: LeverPyBulletEnv, script: list) -> float:
    """Wall time of the same trajectory driven through bare pybullet calls: the servo targets of each
    step (the motor calls the physics needs), then the substeps; no observations, no task logic."""
    sim, client_id = env.sim, env.sim.client_id
    start = time.perf_counter()
    for kind, payload in script:
        if kind == "reset":
            sim.reset(*payload)
            continue
        sim.command(payload)
        for _ in range(sim.substeps):
            pybullet.stepSimulation(physicsClientId=client_id)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="env steps per round")
    parser.add_argument("--rounds", type=int, default=5, help="env/raw pairs, interleaved against drift")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    env = LeverPyBulletEnv()
    substeps = env.sim.substeps
    run_env(env, 200, args.seed)  # warm-up
    rounds = []
    for r in range(args.rounds):
        env_time, physics_in_env, script = run_env(env, args.steps, args.seed + 1000 * r)
        raw_time = run_raw(env, script)
        rounds.append((env_time, physics_in_env, raw_time))
    env.close()

    env_time, physics_in_env, raw_time = (float(np.median(column)) for column in zip(*rounds))
    overhead = float(np.median([e / r - 1 for e, _, r in rounds]))
    overhead_inside = float(np.median([e / p - 1 for e, p, _ in rounds]))
    env_rate = args.steps / env_time
    raw_rate = args.steps * substeps / raw_time
    physics_rate = raw_rate / substeps  # env steps/s if the env cost nothing beyond the physics
    result = {
        "benchmark": "env_speed",
        "backend": "pybullet",
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "substeps_per_step": substeps,
        "env_steps_per_s": round(env_rate, 1),
        "raw_stepSimulation_per_s": round(raw_rate, 1),
        "raw_equivalent_env_steps_per_s": round(physics_rate, 1),
        "overhead_vs_raw": round(overhead, 4),
        "overhead_vs_physics_inside_env": round(overhead_inside, 4),
        "target_overhead": 0.25,
        "meets_target": overhead <= 0.25,
    }
    print(f"{'measure (median of ' + str(args.rounds) + ' rounds)':<42} {'value':>10}")
    print(f"{'env steps/s (PyBullet, random actions)':<42} {env_rate:>10.1f}")
    print(f"{'raw stepSimulation calls/s, same steps':<42} {raw_rate:>10.1f}")
    print(f"{'  = env steps/s at ' + str(substeps) + ' substeps':<42} {physics_rate:>10.1f}")
    print(f"{'env overhead vs raw replay':<42} {overhead:>10.1%}")
    print(f"{'env overhead vs its own physics time':<42} {overhead_inside:>10.1%}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
