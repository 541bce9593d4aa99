"""Rerun recordings of episodes: the arm and the lever moving in 3D beside the time series of one episode.

Everything per step is on the ``STEP_TIMELINE`` sequence timeline, under ``/world/...`` (3D) and
``/episode/...`` (scalars), so other recordings with the same recording id (the explain stage's SHAP
values under ``/shap/...``) line up with it in the viewer.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from envs import kinematics
from envs.params import (
    ARM,
    FINGER_LENGTH,
    GRIPPER_JOINT_NAMES,
    HANDLE_RADIUS,
    LEVER_PIVOT_HEIGHT,
    LEVER_STICK_WIDTH,
)
from envs.task import ACTION_NAMES, handle_position
from lever_flow.episodes import GOAL_ANGLE, LEVER_ANGLE, LEVER_BASE, EpisodeRecord

RERUN_APP_ID = "lever-flow"
STEP_TIMELINE = "step"  # the Rerun timeline every per-step value is logged on

_FINGER = ARM.joint(GRIPPER_JOINT_NAMES[0]).xyz  # left finger joint in link5: (along the gripper, aside, 0)
_BASE_TOP = (ARM.joints[0].xyz[0], ARM.joints[0].xyz[2])  # joint1's origin in the arm plane (rho, z)
_ARM_COLOUR = (200, 200, 210)
_LEVER_COLOUR = (230, 140, 40)
_GOAL_COLOUR = (60, 200, 90)


def blueprint() -> rrb.Blueprint:
    """The default layout: the 3D scene beside the lever angle, the actions and the reward over steps."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="scene"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/episode/lever", name="lever angle, goal, error (rad)"),
                rrb.TimeSeriesView(origin="/episode/action", name="actions"),
                rrb.TimeSeriesView(origin="/episode/reward", name="reward"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _to_world(rho_z: np.ndarray, heading: float) -> np.ndarray:
    """Points (rho, z) of the arm plane at joint1 = ``heading`` in the robot base frame."""
    return np.array([kinematics.from_arm_plane(rho, z, heading) for rho, z in np.atleast_2d(rho_z)])


def arm_points(joints: np.ndarray) -> np.ndarray:
    """The arm's polyline base -> joint2 -> joint3 -> joint4 -> end effector, (6, 3), from joints 1-4."""
    planar = np.array([(_BASE_TOP[0], 0.0), _BASE_TOP, *kinematics.planar_points(joints)])
    return _to_world(planar, float(joints[0]))


def finger_segments(joints: np.ndarray, fingers: np.ndarray) -> list[np.ndarray]:
    """Both fingers as segments along the gripper axis, each ``fingers[i]`` m out of its closed stop."""
    heading, pitch = float(joints[0]), float(np.sum(joints[1:4]))
    wrist = kinematics.planar_points(joints)[2]
    axis = np.array([math.cos(pitch), -math.sin(pitch)])
    root = _to_world(wrist + _FINGER[0] * axis, heading)[0]
    tip = _to_world(wrist + (_FINGER[0] + FINGER_LENGTH) * axis, heading)[0]
    aside = np.array([-math.sin(heading), math.cos(heading), 0.0])  # the arm plane's normal
    return [
        np.stack([root, tip]) + side * (_FINGER[1] + opening) * aside
        for side, opening in zip((1.0, -1.0), fingers)
    ]


def _lever_heading(lever: np.ndarray) -> float:
    return math.atan2(float(lever[1]), float(lever[0]))


def record_episode(record: EpisodeRecord, path: str | Path, recording_id: str) -> Path:
    """Write ``record`` as a Rerun recording at ``path`` with the default blueprint; returns the path."""
    path = Path(path)
    stream = rr.RecordingStream(RERUN_APP_ID, recording_id=recording_id)
    stream.save(path, default_blueprint=blueprint())
    lever = record.states[0, LEVER_BASE].astype(float)
    heading = _lever_heading(lever)
    pivot = lever + np.array([0.0, 0.0, LEVER_PIVOT_HEIGHT])
    goal = float(record.states[0, GOAL_ANGLE])

    stream.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    stream.log(
        "/world/lever/post",
        rr.LineStrips3D([[lever, pivot]], radii=LEVER_STICK_WIDTH, colors=_LEVER_COLOUR),
        static=True,
    )
    goal_handle = handle_position(lever, heading, goal)
    stream.log(
        "/world/goal",
        rr.LineStrips3D([[pivot, goal_handle]], radii=LEVER_STICK_WIDTH / 4, colors=_GOAL_COLOUR),
        rr.Points3D([goal_handle], radii=HANDLE_RADIUS / 2, colors=_GOAL_COLOUR, labels=["goal"]),
        static=True,
    )
    stream.log("/episode/lever/goal", rr.SeriesLines(colors=_GOAL_COLOUR, names="goal"), static=True)
    stream.log("/episode/lever/angle", rr.SeriesLines(colors=_LEVER_COLOUR, names="lever angle"), static=True)
    stream.log("/episode/lever/error", rr.SeriesLines(names="|angle - goal|"), static=True)
    stream.log(
        "/episode/lever/threshold", rr.SeriesLines(colors=(150, 150, 150), names="threshold"), static=True
    )

    errors = record.errors
    for t, state in enumerate(record.states):
        stream.set_time(STEP_TIMELINE, sequence=t)
        joints, fingers = state[0:4].astype(float), state[4:6].astype(float)
        handle = handle_position(lever, heading, float(state[LEVER_ANGLE]))
        stream.log("/world/arm/links", rr.LineStrips3D([arm_points(joints)], radii=0.01, colors=_ARM_COLOUR))
        stream.log("/world/arm/fingers", rr.LineStrips3D(finger_segments(joints, fingers), radii=0.003))
        stream.log("/world/arm/end_effector", rr.Points3D([record.end_effector[t]], radii=0.006))
        stream.log(
            "/world/lever/stick",
            rr.LineStrips3D([[pivot, handle]], radii=LEVER_STICK_WIDTH / 2, colors=_LEVER_COLOUR),
        )
        stream.log("/world/lever/handle", rr.Points3D([handle], radii=HANDLE_RADIUS, colors=_LEVER_COLOUR))
        stream.log("/episode/lever/angle", rr.Scalars(float(state[LEVER_ANGLE])))
        stream.log("/episode/lever/goal", rr.Scalars(float(state[GOAL_ANGLE])))
        stream.log("/episode/lever/error", rr.Scalars(float(errors[t])))
        stream.log("/episode/lever/threshold", rr.Scalars(record.threshold))
        if t < len(record.actions):  # the action taken in state t and the reward it earned
            for name, value in zip(ACTION_NAMES, record.actions[t]):
                stream.log(f"/episode/action/{name}", rr.Scalars(float(value)))
            stream.log("/episode/reward", rr.Scalars(float(record.rewards[t])))
    stream.flush()
    stream.disconnect()
    return path
