"""Measure the arm that is connected: how late its state reads come back, how each arm joint answers a small
step, and which reality profile (envs/reality.py) that is nearest, so that a user sees the gap before a
policy runs on the arm.

The move is small and slow: the arm walks home at ``reset_step`` a period, each joint is stepped by
``STEP`` rad through ``Robot.act`` (the step and joint limits clip it) and walked back. The stiffness is the
scale of the model's servo gains whose simulated step response matches the measured one best.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from envs.hardware import xm430
from envs.hardware.errors import HardwareError
from envs.hardware.robot import LOWER, UPPER
from envs.hardware.sim import HardwareSim
from envs.kinematics import heading_to
from envs.mujoco_sim import MuJoCoSim
from envs.params import ARM_JOINT_NAMES, GRIPPER_OPEN, HOME
from envs.reality import FTDI_LATENCY_TIMER, PROFILES, RealityProfile

STEP = 0.06  # rad: well under the step limit, well over the play in the gears
SETTLE = 1.0  # s of holding the pose before each step: the walk home has settled by then
RESPONSE_TIME = 0.5  # s of each step response recorded
LATENCY_READS = 40
STIFFNESS_GRID = np.geomspace(0.2, 3.0, 55)  # the scales tried, ~5 % apart, within a profile's (0, 3]
MEASURED_JOINTS = ARM_JOINT_NAMES[1:]  # joints 2-4, the ones a profile's servo_stiffness names


@dataclass(frozen=True)
class StepResponse:
    joint: str
    step: float  # rad, the step that was sent (after the safety clips)
    times: np.ndarray  # s after the step was sent, when each reading was asked for
    moved: np.ndarray  # rad the joint had moved from where it stood then


@dataclass(frozen=True)
class ArmMeasurement:
    pose: np.ndarray  # (4,) the arm joints' goals it was stepped from (rad)
    lever_position: tuple[float, float]  # m, where the lever stood (the model's contact-free scene)
    round_trips: np.ndarray  # s, each state read's
    responses: tuple[StepResponse, ...]

    @property
    def latency(self) -> float:
        """The median round trip of a state read (s): how old a state is when the policy sees it."""
        return float(np.median(self.round_trips))


def measure_arm(hardware: HardwareSim) -> ArmMeasurement:
    """Walk the arm home, time ``LATENCY_READS`` state reads, and step joints 2-4 one after another."""
    robot = hardware.robot
    pose = np.array([hardware.state().joint_positions[0], *HOME[1:]])
    hardware.move_to(pose, GRIPPER_OPEN, "home")
    gripper = xm430.finger_to_servo(GRIPPER_OPEN)
    _hold(hardware, np.array([*pose, gripper]), SETTLE)
    round_trips = []
    for _ in range(LATENCY_READS):
        asked = time.monotonic()
        robot.observe()
        round_trips.append(time.monotonic() - asked)
    responses = []
    for name in MEASURED_JOINTS:
        index = ARM_JOINT_NAMES.index(name)
        goals = np.array([*pose, gripper])
        _hold(hardware, goals, SETTLE)
        goals[index] += STEP if pose[index] <= (LOWER[index] + UPPER[index]) / 2 else -STEP  # inwards
        sent = robot.act(goals)
        start = time.monotonic()
        times, positions = [], []
        while (asked := time.monotonic()) - start < RESPONSE_TIME:
            positions.append(robot.observe().positions[index])
            times.append(asked - start)
        # from the first reading after the step, not one before it: with a latency timer that one is a
        # reply old, and an arm still settling from the walk home has moved since
        moved = np.array(positions) - positions[0]
        step = float(sent[index] - pose[index])
        if not abs(moved[-1]) >= abs(step) / 2:  # its shape would be noise: fit nothing to it
            raise HardwareError(
                f"{name} moved {moved[-1]:+.3f} rad of a {step:+.3f} rad step in {RESPONSE_TIME:g} s: is it "
                "blocked, or its torque off?"
            )
        responses.append(StepResponse(name, step, np.array(times), moved))
        hardware.move_to(pose, GRIPPER_OPEN, "home")
    x, y = hardware.config.lever_position
    return ArmMeasurement(pose, (x, y), np.array(round_trips), tuple(responses))


def _hold(hardware: HardwareSim, goals: np.ndarray, seconds: float) -> None:
    """Send ``goals`` every control period for ``seconds`` (the bus watchdog sees the host alive)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        hardware.robot.act(goals)
        time.sleep(hardware.period)
        hardware.robot.observe()


def model_response(pose: np.ndarray, lever_position, joint: str, step: float, stiffness: float, times):
    """How far ``joint`` of the MuJoCo model moves at ``times`` after a ``step`` from ``pose``, with its servo
    gains scaled by ``stiffness``."""
    index = ARM_JOINT_NAMES.index(joint)
    scales = [1.0] * len(MEASURED_JOINTS)
    scales[MEASURED_JOINTS.index(joint)] = float(stiffness)
    sim = MuJoCoSim(reality=RealityProfile("fit", "a stiffness tried", servo_stiffness=tuple(scales)))
    try:
        x, y = lever_position
        sim.reset(np.array([x, y, 0.0]), heading_to((x, y)), 0.0, pose, GRIPPER_OPEN)
        dt = sim.model.opt.timestep
        targets = np.array([*pose, GRIPPER_OPEN])
        for _ in range(round(SETTLE / dt)):
            sim.substep(targets)
        targets[index] += step
        before = sim.state().joint_positions[index]
        trace = []
        for _ in range(math.ceil(max(times, default=0.0) / dt) + 1):
            trace.append(sim.state().joint_positions[index] - before)
            sim.substep(targets)
    finally:
        sim.close()
    return np.interp(times, np.arange(len(trace)) * dt, trace)


def fitted_stiffness(measurement: ArmMeasurement) -> dict[str, float]:
    """Each measured joint's stiffness: the scale of the model's gains whose step response is closest in
    shape. Each response counts as a share of where it settled: friction leaves a joint at rest anywhere in
    a few counts around its goal, so how far it went depends on where it came from, how fast it went not."""
    fitted = {}
    m = measurement
    for r in m.responses:
        shape = _share(r.moved)
        errors = [
            np.sum(
                (_share(model_response(m.pose, m.lever_position, r.joint, r.step, scale, r.times)) - shape)
                ** 2
            )
            for scale in STIFFNESS_GRID
        ]
        fitted[r.joint] = float(STIFFNESS_GRID[int(np.argmin(errors))])
    return fitted


def _share(moved: np.ndarray) -> np.ndarray:
    """A step response as a share of where it settled (the mean of its last fifth; ``measure_arm`` refuses
    a joint that did not move)."""
    return moved / float(np.mean(moved[-max(1, len(moved) // 5) :]))


def profile_distance(profile: RealityProfile, latency: float, stiffness: dict[str, float]) -> float:
    """How far ``profile`` is from what was measured: latency in latency timers, stiffness in doublings."""
    scales = [stiffness[name] / own for name, own in zip(MEASURED_JOINTS, profile.servo_stiffness)]
    doublings = float(np.mean(np.abs(np.log2(scales))))
    return abs(latency - profile.command_latency) / FTDI_LATENCY_TIMER + doublings


def nearest_profiles(latency: float, stiffness: dict[str, float]) -> list[str]:
    """The profiles nearest to what was measured, best first; more than one when they differ only in what
    this does not measure (backlash, friction, the lever)."""
    distances = {name: profile_distance(p, latency, stiffness) for name, p in PROFILES.items()}
    best = min(distances.values())
    return [name for name, distance in distances.items() if distance <= best + 1e-9]
