"""Rerun recordings of episodes: the arm and the lever moving in 3D beside the time series of one episode.

Everything per step is on the ``STEP_TIMELINE`` sequence timeline, under ``/world/...`` (3D) and
``/episode/...`` (scalars), so other recordings with the same recording id (the explain stage's SHAP
values under ``/shap/...``) line up with it in the viewer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from lever_flow.envs.kinematics import heading_to
from lever_flow.envs.params import ARM, LEVER, LEVER_PIVOT_HEIGHT, LEVER_STICK_WIDTH
from lever_flow.envs.task import ACTION_NAMES, handle_position
from lever_flow.episodes.record import GOAL_ANGLE, LEVER_ANGLE, LEVER_BASE, EpisodeRecord
from lever_flow.episodes.scene import Shapes, arm_poses, lever_poses, shapes

RERUN_APP_ID = "lever-flow"
STEP_TIMELINE = "step"  # the Rerun timeline every per-step value is logged on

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


def _log_shapes(stream: rr.RecordingStream, path: str, scene: Shapes) -> None:
    """A model's boxes under ``path`` and its spheres under ``path/spheres``, solid, in their colours."""
    stream.log(
        path,
        rr.Boxes3D(
            centers=scene.box_centers,
            half_sizes=scene.box_half_sizes,
            quaternions=scene.box_rotations,
            colors=scene.box_colors,
            fill_mode="solid",
        ),
    )
    if scene.sphere_centers:
        stream.log(
            f"{path}/spheres",
            rr.Ellipsoids3D(
                centers=scene.sphere_centers,
                half_sizes=[[r, r, r] for r in scene.sphere_radii],
                colors=scene.sphere_colors,
                fill_mode="solid",
            ),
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
    goal_handle = handle_position(lever, heading, goal)
    stream.log(
        "/world/goal",
        rr.LineStrips3D([[pivot, goal_handle]], radii=LEVER_STICK_WIDTH / 4, colors=_GOAL_COLOUR),
        rr.Points3D([goal_handle], radii=0.01, colors=_GOAL_COLOUR, labels=["goal"]),
        static=True,
    )
    stream.log(
        "/world/arm/end_effector_path",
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
        _log_shapes(stream, "/world/arm/links", shapes(ARM, arm_poses(state)))
        _log_shapes(
            stream, "/world/lever/links", shapes(LEVER, lever_poses(lever, float(state[LEVER_ANGLE])))
        )
        stream.log("/world/arm/end_effector", rr.Points3D([record.end_effector[t]], radii=0.005))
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
