"""Why a policy scores lower on the emulated arm than in MuJoCo: the same policy on the paper's five test
episodes, in MuJoCo and through the deploy's hardware path on the emulator, and in MuJoCo again with one
difference of the hardware path at a time.

    python benchmarks/deploy_gap.py --agent CHECKPOINT [--repeats 3]

The emulator runs MuJoCo too (the same model), so what differs is the hardware path: the start pose the arm
walks to (within the reset's tolerance, sagging under gravity, where MuJoCo's reset puts the joints exactly
on it), what the sensors report (12-bit encoders, velocity in 0.229 rpm units, the lever through a 10-bit
ADC streamed at 100 Hz) and real time (each step's observation is read when the period ends, late or not).
Rows:

- ``mujoco``: the train stage's test episodes (``envs.task.PAPER_TEST_EPISODES``);
- ``emulator``: the deploy stage's path (``hardware_env`` on ``lever-flow emulate``), ``--repeats`` times;
- ``mujoco + sensors``: MuJoCo whose observation is quantised as the servos and the ADC quantise it;
- ``mujoco + start pose``: MuJoCo started from the joints the emulator's arm stood at (its first state);
- ``mujoco + both``;
- ``mujoco, start off N x``: MuJoCo started ``--start-draws`` times from home poses whose joints 2-4 are off
  by up to the arm reset's tolerance (``START_POSE_TOLERANCE``, uniform), solved episodes of 5N: how far a
  policy is from a knife edge that a few mrad of sag flips.

Per episode: success, final error and the first step at which the lever has moved 0.02 rad (how long the
policy took to get the handle moving); then the largest start-state difference to MuJoCo's, and a final JSON
line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from envs.emulator.process import EmulatorProcess
from envs.hardware import xm430
from envs.hardware.lever_sensor import adc_to_angle, angle_to_adc
from envs.hardware.robot import HardwareConfig
from envs.hardware.sim import hardware_env
from envs.mujoco_sim import LeverMuJoCoEnv
from envs.params import START_POSE_TOLERANCE
from envs.task import PAPER_TEST_EPISODES, STATE_NAMES, TaskConfig
from lever_flow.agent.checkpoint import load_policy
from lever_flow.episodes.record import EpisodeRecord, run_episode

LEVER = STATE_NAMES.index("lever_angle")
MOVED = 0.02  # rad of lever travel that counts as moving it


class HardwareSensing(LeverMuJoCoEnv):
    """MuJoCo whose observations pass through the hardware's sensors: joint positions on a 4096-step
    encoder, velocities in 0.229 rpm units, the lever angle through the calibrated 10-bit ADC."""

    def __init__(self, task: TaskConfig, hardware: HardwareConfig, sensors: bool, start_joints=None):
        super().__init__(task)
        self.hardware, self.sensors, self.start_joints = hardware, sensors, start_joints

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        if self.start_joints is not None:  # where the emulator's arm stood when its episode began
            joints = self.start_joints.pop(0)
            e = self.episode
            self.sim.reset(e.lever_position, e.heading, e.lever_angle, joints[:4], joints[4], self.dynamics)
            self._state = self.sim.state()
            obs = self._observation()
        return self._sense(obs), info

    def step(self, action):
        obs, *rest = super().step(action)
        return (self._sense(obs), *rest)

    def _sense(self, obs):
        if not self.sensors:
            return obs
        o = obs["observation"].astype(float)
        for i in range(4):
            o[i] = xm430.raw_to_rad(xm430.rad_to_raw(o[i]))
        finger = xm430.servo_to_finger(xm430.raw_to_rad(xm430.rad_to_raw(xm430.finger_to_servo(o[4]))))
        o[4] = o[5] = finger
        o[6:12] = np.round(o[6:12] / xm430.VELOCITY_UNIT) * xm430.VELOCITY_UNIT
        o[10] = o[11] = xm430.servo_to_finger(
            np.round(xm430.finger_to_servo(o[10]) / xm430.VELOCITY_UNIT) * xm430.VELOCITY_UNIT
        )
        h = self.hardware
        o[LEVER] = adc_to_angle(
            angle_to_adc(o[LEVER], h.adc_zero, h.rad_per_count), h.adc_zero, h.rad_per_count
        )
        return {**obs, "observation": o.astype(np.float32)}


def first_move(record: EpisodeRecord) -> int | None:
    travel = np.abs(record.states[:, LEVER] - record.states[0, LEVER])
    moved = np.nonzero(travel > MOVED)[0]
    return int(moved[0]) if moved.size else None


def describe(records: list[EpisodeRecord]) -> dict:
    return {
        "success": [bool(r.success) for r in records],
        "final_error": [round(r.final_error, 4) for r in records],
        "first_move": [first_move(r) for r in records],
    }


def mujoco_episodes(policy, task, hardware, sensors=False, start_joints=None) -> list[EpisodeRecord]:
    env = HardwareSensing(task, hardware, sensors, list(start_joints) if start_joints is not None else None)
    try:
        return [run_episode(env, policy, seed=i, options=o) for i, o in enumerate(PAPER_TEST_EPISODES)]
    finally:
        env.close()


def emulator_episodes(policy, task, hardware) -> list[EpisodeRecord]:
    with EmulatorProcess(hardware) as emulator:
        env = hardware_env(emulator.config, task, emulated=True, say=lambda line: None)
        try:
            return [run_episode(env, policy, options=dict(o)) for o in PAPER_TEST_EPISODES]
        finally:
            env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True, help="a train stage's checkpoint (checkpoint/agent.pt)")
    parser.add_argument("--repeats", type=int, default=3, help="deploys on the emulator")
    parser.add_argument("--start-draws", type=int, default=20, help="MuJoCo runs from start poses off home")
    args = parser.parse_args()
    policy = load_policy(args.agent)
    task, hardware = TaskConfig(), HardwareConfig()

    nominal = mujoco_episodes(policy, task, hardware)
    rows: dict[str, dict] = {"mujoco": describe(nominal)}
    starts = []
    for repeat in range(args.repeats):
        records = emulator_episodes(policy, task, hardware)
        rows[f"emulator {repeat + 1}"] = describe(records)
        starts.append([r.states[0, :5].astype(float) for r in records])  # joints 1-4, finger (m)
    joints = starts[0]
    rows["mujoco + sensors"] = describe(mujoco_episodes(policy, task, hardware, sensors=True))
    rows["mujoco + start pose"] = describe(mujoco_episodes(policy, task, hardware, start_joints=joints))
    rows["mujoco + both"] = describe(mujoco_episodes(policy, task, hardware, True, joints))
    nominal_start = [r.states[0, :5].astype(float) for r in nominal]
    rng, draws = np.random.default_rng(0), []
    for _ in range(args.start_draws):
        off = [q + np.r_[0, rng.uniform(-1, 1, 3) * START_POSE_TOLERANCE, 0] for q in nominal_start]
        draws.append(describe(mujoco_episodes(policy, task, hardware, start_joints=off)))
    off_pose = {key: [value for draw in draws for value in draw[key]] for key in draws[0]}

    print(f"\n{'run':<22} {'solved':>6}  final error per episode            first move (step) per episode")
    for name, row in rows.items():
        errors = " ".join(f"{e:.3f}" for e in row["final_error"])
        moves = " ".join(f"{'-' if m is None else m:>3}" for m in row["first_move"])
        print(f"{name:<22} {sum(row['success']):>4}/5  {errors:<35} {moves}")
    solved = np.array(off_pose["success"]).reshape(args.start_draws, 5).sum(axis=0)
    print(
        f"{f'mujoco, start off {args.start_draws} x':<22} {solved.sum():>4}/{5 * args.start_draws}  "
        f"solved per episode: {' '.join(map(str, solved))} of {args.start_draws} (home poses up to "
        f"{START_POSE_TOLERANCE} rad off on joints 2-4)"
    )
    rows[f"mujoco, start off {args.start_draws} x"] = off_pose
    gaps = []
    for i, (sim_state, emulated) in enumerate(zip(nominal_start, joints)):
        gap = np.abs(emulated[:4] - sim_state[:4])
        gaps.append(float(gap.max()))
        print(
            f"episode {i}: the emulator's start joints differ from MuJoCo's by up to {gap.max():.4f} rad "
            f"({STATE_NAMES[int(gap.argmax())]})"
        )
    print(json.dumps({"benchmark": "deploy_gap", "rows": rows, "start_joint_gap_rad": gaps}))


if __name__ == "__main__":
    main()
