"""The paper's evaluation figures of a set of episodes: lever-angle error per step, and the end effector's
task-space x–z trajectory with the gripper's open/close changes marked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # the object API: no pyplot state, no GUI backend

from envs import kinematics
from envs.params import GRIPPER_CLOSED, GRIPPER_OPEN
from envs.task import ACTION_NAMES, STATE_NAMES
from lever_flow.episodes.record import EpisodeRecord

GRIPPER = ACTION_NAMES.index("gripper")  # >= 0 opens, < 0 closes
FINGER = STATE_NAMES.index("gripper_left_joint_pos")


def gripper_changes(record: EpisodeRecord) -> list[tuple[int, bool]]:
    """Steps whose gripper command differs from the gripper's state before it (True: opens). The first
    command is compared with how open the fingers were at the start."""
    was_open = record.states[0, FINGER] > (GRIPPER_OPEN + GRIPPER_CLOSED) / 2
    opened = np.concatenate([[was_open], record.actions[:, GRIPPER] >= 0])
    return [(t, bool(opened[t + 1])) for t in range(len(record.actions)) if opened[t + 1] != opened[t]]


def error_plot(records: list[EpisodeRecord], path: str | Path) -> None:
    """|lever angle - goal| against step, one line per episode, the success band shaded."""
    figure = Figure(figsize=(7, 4), layout="constrained")
    ax = figure.add_subplot()
    for i, record in enumerate(records):
        ax.plot(np.arange(len(record.errors)), record.errors, label=f"episode {i + 1}")
    ax.axhspan(0, records[0].threshold, color="tab:green", alpha=0.2, label="success threshold")
    ax.set(xlabel="step", ylabel="lever angle error (rad)", title="Lever angle error per step")
    ax.set_xlim(0, max(len(r.errors) for r in records) - 1)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize="small")
    figure.savefig(path, dpi=120)


def trajectory_plot(records: list[EpisodeRecord], path: str | Path) -> None:
    """The end effector in the arm's vertical plane (horizontal distance from the robot base, height),
    gripper openings marked ^ and closings v at the position where the command changed."""
    figure = Figure(figsize=(6, 5), layout="constrained")
    ax = figure.add_subplot()
    for i, record in enumerate(records):
        heading = float(record.states[0, 0])
        rho_z = np.array([kinematics.to_arm_plane(p, heading) for p in record.end_effector])
        (line,) = ax.plot(rho_z[:, 0], rho_z[:, 1], label=f"episode {i + 1}")
        ax.plot(*rho_z[0], "o", color=line.get_color(), markersize=4)
        for t, opened in gripper_changes(record):
            ax.plot(*rho_z[t], "^" if opened else "v", color=line.get_color(), markersize=8, mec="black")
    ax.plot([], [], "o", color="grey", label="start")
    ax.plot([], [], "^", color="grey", mec="black", label="gripper opens")
    ax.plot([], [], "v", color="grey", mec="black", label="gripper closes")
    ax.set(xlabel="x in the arm plane (m)", ylabel="z (m)", title="End-effector trajectory", aspect="equal")
    ax.legend(fontsize="small")
    figure.savefig(path, dpi=120)
