"""The real arm as a ``LeverSim`` back-end, so the same ``LeverEnv`` task logic (observation layout, joint
targets, reward) runs on hardware: a step sends the targets, waits for the next control period and reads
the state back; the end effector comes from the analytic forward kinematics."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from envs.hardware import xm430
from envs.hardware.errors import HardwareError
from envs.hardware.robot import HardwareConfig, Robot, RobotState
from envs.kinematics import forward_kinematics
from envs.lever_env import LeverEnv
from envs.params import GRIPPER_OPEN, HOME, START_POSE_TOLERANCE
from envs.randomization import Dynamics
from envs.sim import SimState
from envs.task import TaskConfig

POSE_TIMEOUT = 20.0  # s to reach a start pose before giving up
GRIPPER_SETTLE = 0.3  # s for the gripper after the arm is in place
EMULATED_PLACEMENT_TIMEOUT = 2.0  # s: the emulator places its lever at once
TORQUE_OFF_FAILED = "torque may still be on, switch the arm's power off: "


class HardwareSim:
    """OpenMANIPULATOR-X and the lever sensor, connected on construction and released by ``close``.

    ``emulated`` places the lever itself through the emulator's ``P`` command; on the real arm ``say``
    asks the operator to, and the reset waits until the sensor reads the episode's start angle.
    """

    def __init__(
        self,
        config: HardwareConfig,
        control_period: float = TaskConfig.control_period,
        emulated: bool = False,
        say: Callable[[str], None] = print,
    ) -> None:
        config.check_control_period(control_period)
        self.config, self.period, self.emulated, self.say = config, control_period, emulated, say
        self.robot = Robot(config)
        self.robot.connect()
        try:
            self._state = self.robot.observe()
        except BaseException:
            self.robot.disconnect()
            raise
        self._tick = time.monotonic()
        self._lever_base: tuple[float, float] | None = None

    def reset(self, lever_position, heading, lever_angle, arm_joints, gripper, dynamics=None) -> None:
        if dynamics is not None and dynamics != Dynamics():
            raise ValueError("the real arm cannot randomise its dynamics: turn task.randomization off")
        # out of the lever's way first: release the handle and draw back to home in the arm's plane, and
        # only then turn to face the next lever (turning with the handle between the fingers pushes it
        # sideways, and the arm stalls against the lever)
        facing = self._state.positions[0]
        self.move_to(np.array([facing, *HOME[1:]]), GRIPPER_OPEN, "home")
        if abs(heading - facing) > START_POSE_TOLERANCE:
            self.move_to(np.array([heading, *HOME[1:]]), GRIPPER_OPEN, "home facing the lever")
        self._place_lever(lever_position, lever_angle)
        self.move_to(np.asarray(arm_joints, dtype=float), gripper, "the episode's start pose")
        self._tick = time.monotonic()

    def _wait_period(self) -> None:
        """Sleep to the next control tick; a late step starts the schedule afresh instead of bunching."""
        self._tick += self.period
        delay = self._tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._tick = time.monotonic()

    def move_to(self, arm: np.ndarray, gripper: float, pose: str) -> None:
        """Walk the arm to ``arm`` (called ``pose`` in errors) at ``reset_step`` per period (slowly, through
        the same safety limits)."""
        gripper_goal = xm430.finger_to_servo(gripper)
        # from where the arm is now, on a fresh schedule: whoever drove it last may have gone round this
        self._state = self.robot.observe()
        self._tick = start = time.monotonic()
        settled_at = None
        while True:
            error = arm - self._state.positions[:4]
            if np.max(np.abs(error)) < START_POSE_TOLERANCE:
                settled_at = settled_at or time.monotonic()
                if time.monotonic() - settled_at > GRIPPER_SETTLE:
                    return
            if time.monotonic() - start > POSE_TIMEOUT:
                worst = int(np.argmax(np.abs(error)))
                raise HardwareError(
                    f"the arm did not reach {pose} within {POSE_TIMEOUT:g} s: "
                    f"{xm430.SERVO_NAMES[worst]} is {error[worst]:+.3f} rad off"
                )
            step = np.clip(error, -self.config.reset_step, self.config.reset_step)
            self.robot.act(np.array([*(self._state.positions[:4] + step), gripper_goal]))
            self._wait_period()
            self._state = self.robot.observe()

    def _place_lever(self, lever_position, angle: float) -> None:
        x, y = (float(v) for v in np.asarray(lever_position)[:2])
        c = self.config
        if self.emulated:
            self.robot.sensor.send(f"P,{x:.6f},{y:.6f},{angle:.6f}")
            timeout = EMULATED_PLACEMENT_TIMEOUT
        else:
            where = "" if self._lever_base == (x, y) else f"with its base at x={x:.3f} m, y={y:.3f} m and "
            self.say(f"place the lever {where}at {angle:+.3f} rad (within {c.placement_tolerance} rad)")
            timeout = c.placement_timeout
        self._lever_base = (x, y)
        deadline = time.monotonic() + timeout
        while abs(self._state.lever_angle - angle) > c.placement_tolerance:
            if time.monotonic() > deadline:
                raise HardwareError(
                    f"lever sensor on {c.lever_port} reads {self._state.lever_angle:+.3f} rad, not the "
                    f"episode's start {angle:+.3f} rad (+-{c.placement_tolerance}) after {timeout:g} s"
                )
            self.robot.hold()
            self._wait_period()
            self._state = self.robot.observe()

    def step(self, arm_targets, gripper_target) -> None:
        self.robot.act(np.array([*arm_targets, xm430.finger_to_servo(gripper_target)]))
        self._wait_period()
        self._state = self.robot.observe()

    def state(self) -> SimState:
        return sim_state(self._state)

    def render(self, width: int, height: int) -> np.ndarray:
        raise RuntimeError("the real arm has no camera to render from; review its episodes in Rerun")

    def close(self) -> None:
        """Torque off and both ports closed; a HardwareError naming every servo whose torque-off failed (the
        arm may still hold its pose: switch its power off)."""
        problems = self.robot.disconnect()
        if problems:
            raise HardwareError(TORQUE_OFF_FAILED + "; ".join(problems))


def sim_state(state: RobotState) -> SimState:
    """The task's joint layout from servo readings: both fingers follow the one gripper servo."""
    finger = xm430.servo_to_finger(state.positions[4])
    finger_speed = xm430.servo_to_finger(state.velocities[4])
    return SimState(
        joint_positions=np.array([*state.positions[:4], finger, finger]),
        joint_velocities=np.array([*state.velocities[:4], finger_speed, finger_speed]),
        end_effector=forward_kinematics(state.positions[:4]),
        lever_angle=state.lever_angle,
    )


def hardware_env(
    config: HardwareConfig, task: TaskConfig, emulated: bool = False, say: Callable[[str], None] = print
) -> LeverEnv:
    """The lever task on the real arm (or the emulator)."""
    return LeverEnv(HardwareSim(config, task.control_period, emulated, say), task)
