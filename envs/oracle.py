"""A scripted expert for the lever task: approach, grasp the handle, turn it to the goal, let go.

It reads only the observation (so it runs on any back-end, the real arm included) and plans with the
analytic planar IK. It proves the task solvable with this physics; it is not part of the learning agent.
"""

from __future__ import annotations

import math

import numpy as np

from envs import task
from envs.params import GRIPPER_CLOSED, GRIPPER_OPEN

_STANDOFF = 0.045  # m the end effector backs off the handle along its axis before and after grasping
_REACHED = 0.02  # rad: joints this close to their target count as there
_PASSING = 0.05  # rad: ... and this close to a waypoint
_INSERTED = 0.02  # rad: ... and this close to the grasp, where the fingers start closing
_SETTLED_SPEED = 0.05  # rad/s: joints slower than this have stopped moving
_SETTLED_ERROR = 0.06  # rad: ...and count as there when this close
_CLOSE_STEPS = 8  # control periods the fingers get at most to close on the handle
_HALF_OPEN = (GRIPPER_OPEN + GRIPPER_CLOSED) / 2
_OPEN_STEPS = 3
_MAX_LEAD = 0.15  # rad the commanded lever angle may run ahead of the measured one
_NEAR_GOAL = 0.05  # rad: inside this the integral acts...
_INTEGRAL_GAIN = 0.3  # ...adding this fraction of the error per step
_HOLD_TOLERANCE = 0.008  # rad: turning stops this close to the goal...
_STILL = 0.002  # rad per step: ...once the lever has come to rest
_REGRASP_ERROR = 0.018  # rad: after letting go, a lever further than this from the goal is grasped again


class OracleController:
    """Phases: [approach -> insert ->] close -> turn -> release -> retreat (-> approach if it drifted)."""

    def __init__(self, config: task.TaskConfig | None = None):
        self.config = config or task.TaskConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = "start"
        self._timer = 0
        self._pitch = math.pi / 2
        self._command = 0.0  # lever angle the turn is heading for
        self._bias = 0.0  # integral correction of that angle
        self._last_angle = math.nan

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        o = obs["observation"].astype(float)
        q, lever_position, lever_angle = o[0:4], o[12:15], float(o[18])
        goal = float(obs["desired_goal"][0])
        heading = float(q[0])
        fingers = o[4]
        error = goal - lever_angle

        if self.phase == "start":  # a grasping start: fingers already closed on the handle
            handle = task.handle_position(lever_position, heading, lever_angle)
            on_handle = np.linalg.norm(o[15:18] + lever_position - handle) < 0.01 and fingers < _HALF_OPEN
            self.phase, self._timer = ("close" if on_handle else "approach"), 0
            if on_handle:
                self._pitch = float(q[1] + q[2] + q[3])

        gripper = GRIPPER_OPEN
        target = None
        if self.phase == "approach":
            target = self._joints_for(lever_position, heading, lever_angle, standoff=_STANDOFF)
            if self._at(o, target, _PASSING):  # the standoff is a waypoint: pass it, don't stop there
                self.phase = "insert"
        elif self.phase == "insert":
            target = self._joints_for(lever_position, heading, lever_angle)
            if self._at(o, target, _INSERTED):
                self.phase, self._timer = "close", 0
        elif self.phase == "close":
            target, gripper = self._joints_for(lever_position, heading, lever_angle), GRIPPER_CLOSED
            self._timer += 1
            closed = self._timer >= 2 and abs(o[10]) < 0.01  # fingers stopped: on the handle
            if closed or self._timer >= _CLOSE_STEPS:
                self.phase, self._bias = "turn", 0.0
        elif self.phase == "turn":
            # Head for the goal, never more than _MAX_LEAD ahead of the lever; near it, a slow integral
            # takes out what a sagging or lagging arm leaves.
            gripper = GRIPPER_CLOSED
            if abs(error) < _NEAR_GOAL:
                self._bias += _INTEGRAL_GAIN * error
            self._command = float(
                np.clip(goal + self._bias, lever_angle - _MAX_LEAD, lever_angle + _MAX_LEAD)
            )
            target = self._joints_for(lever_position, heading, self._command)
            still = abs(lever_angle - self._last_angle) < _STILL
            if abs(error) < _HOLD_TOLERANCE and still:
                self.phase, self._timer = "release", 0
        elif self.phase == "release":
            target = self._joints_for(lever_position, heading, lever_angle)
            self._timer += 1
            if self._timer >= _OPEN_STEPS:
                self.phase = "retreat"
        else:  # retreat, then wait; grasp again if the lever is not where it should be
            target = self._joints_for(lever_position, heading, lever_angle, standoff=_STANDOFF)
            if self._at(o, target) and abs(error) > _REGRASP_ERROR:
                self.phase = "insert"

        self._last_angle = lever_angle
        action = np.zeros(task.ACTION_SIZE, dtype=np.float32)
        if target is not None:  # scaled as a whole, so the joints move along the planned direction
            step = (target - q[1:4]) / self.config.action_scale
            action[:3] = step / max(1.0, float(np.max(np.abs(step))))
        action[3] = 1.0 if gripper == GRIPPER_OPEN else -1.0
        return action

    def _joints_for(self, lever_position, heading, angle, standoff: float = 0.0) -> np.ndarray | None:
        """Joints 2–4 putting the end effector ``standoff`` behind the handle at lever ``angle``."""
        angle = float(np.clip(angle, -1.25, 1.25))
        grasp = task.grasp_joints(lever_position, heading, angle, self._pitch, standoff)
        if grasp is None:
            return None
        joints, self._pitch = grasp
        return joints

    @staticmethod
    def _at(o: np.ndarray, target: np.ndarray | None, tolerance: float = _REACHED) -> bool:
        """Joints 2–4 at ``target``, or settled close to it (a compliant servo sags under gravity)."""
        if target is None:
            return False
        error = float(np.max(np.abs(target - o[1:4])))
        settled = float(np.max(np.abs(o[7:10]))) < _SETTLED_SPEED
        return error < tolerance or (settled and error < _SETTLED_ERROR)


def rollout(env, controller: OracleController, seed: int | None = None, options: dict | None = None):
    """Run one episode; returns the final lever-angle error (rad) and whether it succeeded."""
    obs, info = env.reset(seed=seed, options=options)
    controller.reset()
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(controller(obs))
        done = terminated or truncated
    return info["lever_angle_error"], info["is_success"]
