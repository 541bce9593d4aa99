"""The PyBullet -> MuJoCo servo gap: how far the same action moves the arm and the fingers in each back-end,
and (with ``--agent``) what a PyBullet-trained policy scores in MuJoCo as MuJoCo's arm servos are made
stiffer, which tells how much of the transfer gap is the servos' speed.

    python benchmarks/servo_gap.py [--agent benchmarks/.cache/transfer/pretrain_seed0_epochs100_*.pt]
                                   [--gains 1 2 4 8] [--episodes 100]

Travel: from the home pose, a full action held for 5 steps (joints 2-4: +1, -1, +1 of the 0.1 rad per
step the task commands; then the gripper closing), rad per step per joint and mm per step per finger;
then drift: how far joints 2-4 sag in 2 s of zero actions (each step's target is where the joint is, so
only the servo's stiffness and friction hold the arm against gravity).
Stiffer servos: MuJoCo's arm servo stiffness times each ``--gains`` value (damping kept critical, as dynamics
randomisation scales it). Scores are the agent's held-out episodes (half from a grasping start). Prints a
table and a final JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
from pathlib import Path

import numpy as np

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.pybullet_sim import LeverPyBulletEnv
from envs.randomization import Dynamics, DynamicsRandomization
from envs.task import TaskConfig
from lever_flow.agent.checkpoint import load_agent
from lever_flow.agent.loop import held_out_seeds
from lever_flow.episodes.record import run_episodes, summary

ARM_ACTION = np.array([1.0, -1.0, 1.0])
STEPS = 5
HOLD_STEPS = 40  # 2 s of zero actions: each step's target is where the joint is, so only the servo holds


def task(randomization: DynamicsRandomization | None = None) -> TaskConfig:
    """The task as training sees it (half the episodes from a grasping start)."""
    return TaskConfig(randomization=randomization or DynamicsRandomization())


def stiffer_servos(gain: float) -> TaskConfig:
    """The nominal task in MuJoCo, but with the arm servos ``gain`` times as stiff: every randomised
    quantity pinned to its nominal value except the servos' stiffness."""
    nominal = Dynamics()
    ranges = [f.name for f in dataclasses.fields(DynamicsRandomization) if isinstance(f.default, tuple)]
    pinned = {name: (getattr(nominal, name),) * 2 for name in ranges}
    return task(DynamicsRandomization(enabled=True, **{**pinned, "actuator_gain_scale": (gain, gain)}))


def travel(env) -> dict[str, list[float]]:
    """Joint 2-4 travel (rad per step) under a held full action, finger travel (mm per step) while the
    gripper closes, then joint 2-4 drift (rad) over 2 s of zero actions."""

    def hold(action: np.ndarray, steps: int) -> np.ndarray:
        for _ in range(steps):
            observation = env.step(action)[0]["observation"]
        return observation[1:6]  # joints 2-4, both fingers

    closing = np.array([0.0, 0.0, 0.0, -1.0])
    with contextlib.closing(env):
        start = env.reset(seed=0, options={"start": "home"})[0]["observation"][1:6]
        reached = hold(np.array([*ARM_ACTION, 1.0]), STEPS)
        closed = hold(closing, STEPS)
        held = hold(closing, HOLD_STEPS)
    return {
        "arm_rad": [round(float(x), 4) for x in (reached[:3] - start[:3]) / STEPS],
        "finger_mm": [round(float(x) * 1e3, 2) for x in (reached[3:] - closed[3:]) / STEPS],
        "drift_rad": [round(float(x), 4) for x in held[:3] - closed[:3]],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", type=Path, help="a saved agent (train_pybullet.py --save writes them)")
    parser.add_argument("--gains", type=float, nargs="+", default=[1.0, 2.0, 4.0, 8.0])
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()

    rows = {"pybullet": (lambda: LeverPyBulletEnv(task()))}
    for gain in args.gains:
        rows[f"mujoco servos x{gain:g}"] = lambda gain=gain: LeverMuJoCoEnv(stiffer_servos(gain))
    agent = load_agent(args.agent, LeverMuJoCoEnv()) if args.agent else None
    seeds = held_out_seeds(agent.config.seed, args.episodes) if agent else []

    print(
        f"{'back-end':<22} {'rad/step j2 j3 j4':>20} {'mm/step fingers':>15} {'drift in 2 s, rad':>21}"
        + ("  success  home grasp" * bool(agent))
    )
    results = {}
    for name, make_env in rows.items():
        result = travel(make_env())
        arm = " ".join(f"{x:.3f}" for x in result["arm_rad"])
        fingers = " ".join(f"{x:.1f}" for x in result["finger_mm"])
        drift = " ".join(f"{x:+.3f}" for x in result["drift_rad"])
        line = f"{name:<22} {arm:>20} {fingers:>15} {drift:>21}"
        if agent:
            with contextlib.closing(make_env()) as env:
                scores = summary(run_episodes(env, agent.state_policy(), seeds))
            result |= {k: round(v, 3) for k, v in scores.items()}
            shares = (scores[k] for k in ("success_rate", "success_rate_home", "success_rate_grasp"))
            line += "  {:7.2f} {:5.2f} {:5.2f}".format(*shares)
        results[name] = result
        print(line, flush=True)
    print(
        json.dumps(
            {
                "benchmark": "servo_gap",
                "agent": str(args.agent),
                "episodes": args.episodes,
                "results": results,
            }
        )
    )


if __name__ == "__main__":
    main()
