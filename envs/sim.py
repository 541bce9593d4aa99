"""The boundary between the task and whatever moves the joints: a simulator back-end or the real arm."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from envs.randomization import Dynamics


@dataclass(frozen=True)
class SimState:
    """What a back-end measures after a step."""

    joint_positions: np.ndarray  # (6,) joint1..joint4, gripper_left, gripper_right
    joint_velocities: np.ndarray  # (6,) same order
    end_effector: np.ndarray  # (3,) end_effector_link position in the robot base frame
    lever_angle: float  # rad


class LeverSim(Protocol):
    """A back-end: places the arm and lever, applies joint targets for one control period, reports state."""

    def reset(
        self,
        lever_position: np.ndarray,
        heading: float,
        lever_angle: float,
        arm_joints: np.ndarray,
        gripper: float,
        dynamics: Dynamics,
    ) -> None:
        """Put the lever base at ``lever_position`` facing ``heading``, the joints where given, and give
        the lever and servos this episode's ``dynamics`` (back-ends that cannot vary them refuse)."""

    def step(self, arm_targets: np.ndarray, gripper_target: float) -> None:
        """Drive joints 1–4 towards ``arm_targets`` and both fingers to ``gripper_target`` for one period."""

    def state(self) -> SimState: ...

    def render(self, width: int, height: int) -> np.ndarray:
        """An RGB image (height, width, 3) of the scene."""

    def close(self) -> None: ...
