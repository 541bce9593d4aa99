"""Rerun recordings of episodes: the arm and the lever moving in 3D beside the time series of one episode.

The arm and the lever are the generated URDFs (``envs/assets``), logged through Rerun's own URDF support
(``rerun.urdf.UrdfTree``), so the viewer draws the URDF's links; at every step their joints are posed by
transforms between the URDFs' named frames. Everything per step is on the ``STEP_TIMELINE`` sequence
timeline, under ``/world/...`` and ``/tf/...`` (3D) and ``/episode/...`` (scalars), so other recordings with
the same recording id (the explain stage's SHAP values under ``/shap/...``) line up with it in the viewer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.urdf import UrdfTree

from envs.kinematics import heading_to
from envs.params import LEVER, LEVER_PIVOT_HEIGHT, LEVER_STICK_WIDTH
from envs.task import ACTION_NAMES, STATE_NAMES, handle_position
from envs.urdf import ARM_URDF, LEVER_URDF
from lever_flow.episodes.record import GOAL_ANGLE, LEVER_ANGLE, LEVER_BASE, EpisodeRecord

RERUN_APP_ID = "lever-flow"
STEP_TIMELINE = "step"  # the Rerun timeline every per-step value is logged on
WORLD_FRAME = "tf#/world"  # Rerun's implicit frame of the /world entity: the robot base frame
ARM_FRAMES, LEVER_FRAMES = "arm/", "lever/"  # prefixes of each URDF's frame names
JOINT_TRANSFORMS = "/tf"  # each joint's pose per step: /tf/<frame prefix><joint name>

_LEVER_COLOUR = (230, 140, 40)
_GOAL_COLOUR = (60, 200, 90)


def blueprint() -> rrb.Blueprint:
    """The default layout: the 3D scene beside the lever angle, the actions and the reward over steps."""
    return rrb.Blueprint(
        rrb.Horizontal(
            # the URDFs' visual geometry only: their collision shapes are the same boxes
            rrb.Spatial3DView(
                origin="/world", name="scene", contents=["+ /**", "- /world/*/collision_geometries/**"]
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/episode/lever", name="lever angle, goal, error (rad)"),
                rrb.TimeSeriesView(origin="/episode/action", name="actions"),
                rrb.TimeSeriesView(origin="/episode/reward", name="reward"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def joint_values(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """Each URDF joint's value at every step of ``record``: the arm's joints, both fingers, the lever."""
    states = record.states.astype(float)
    values = {
        name.removesuffix("_pos"): states[:, i] for i, name in enumerate(STATE_NAMES) if name.endswith("_pos")
    }
    values[LEVER.joints[0].name] = states[:, LEVER_ANGLE]
    return values


def _log_urdf(stream: rr.RecordingStream, urdf: Path, frames: str, **root_pose) -> UrdfTree:
    """A URDF's links under ``/world/<robot name>``, its root link at ``root_pose`` in the world."""
    name = frames.rstrip("/")
    # each URDF's fixed transforms on an entity of its own: a second static log there would replace them
    tree = UrdfTree.from_file_path(
        urdf, "world", frame_prefix=frames, static_transform_entity_path=f"/tf_static/{name}"
    )
    tree.log_urdf_to_recording(stream)
    root = rr.Transform3D(
        parent_frame=WORLD_FRAME, child_frame=f"{frames}{tree.root_link().name}", **root_pose
    )
    stream.log(f"/tf_static/{name}_in_world", root, static=True)
    return tree


def _log_joints(stream: rr.RecordingStream, tree: UrdfTree, values: dict[str, np.ndarray]) -> None:
    """Every moving joint of ``tree`` at its recorded value per step, one column of transforms per joint."""
    for joint in tree.joints():
        if joint.joint_type == "fixed":
            continue
        series = values[joint.name]
        stream.send_columns(
            f"{JOINT_TRANSFORMS}/{tree.frame_prefix}{joint.name}",
            indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=np.arange(len(series)))],
            # the values the simulator had, a hair past a limit included: drawn as they were
            columns=joint.compute_transform_columns(series.tolist(), clamp=False),
        )


def record_episode(record: EpisodeRecord, path: str | Path, recording_id: str) -> Path:
    """Write ``record`` as a Rerun recording at ``path`` with the default blueprint; returns the path."""
    path = Path(path)
    stream = rr.RecordingStream(RERUN_APP_ID, recording_id=recording_id)
    stream.save(path, default_blueprint=blueprint())
    lever = record.states[0, LEVER_BASE].astype(float)
    heading = heading_to(lever)  # the lever's plane is the arm's
    pivot = lever + np.array([0.0, 0.0, LEVER_PIVOT_HEIGHT])
    goal = float(record.states[0, GOAL_ANGLE])

    stream.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    values = joint_values(record)
    _log_joints(
        stream, _log_urdf(stream, ARM_URDF, ARM_FRAMES), values
    )  # the robot base is the world's origin
    lever_pose = {"translation": lever, "rotation": rr.RotationAxisAngle(axis=(0, 0, 1), radians=heading)}
    _log_joints(stream, _log_urdf(stream, LEVER_URDF, LEVER_FRAMES, **lever_pose), values)

    goal_handle = handle_position(lever, heading, goal)
    stream.log(
        "/world/goal",
        rr.LineStrips3D([[pivot, goal_handle]], radii=LEVER_STICK_WIDTH / 4, colors=_GOAL_COLOUR),
        rr.Points3D([goal_handle], radii=0.01, colors=_GOAL_COLOUR, labels=["goal"]),
        static=True,
    )
    stream.log(
        "/world/end_effector_path",
        rr.LineStrips3D([record.end_effector], radii=0.0015, colors=(120, 160, 255)),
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
        stream.log("/world/end_effector", rr.Points3D([record.end_effector[t]], radii=0.005))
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
