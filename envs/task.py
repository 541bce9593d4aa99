"""The paper's lever task, independent of any simulator: what an episode is, what the agent sees and does.

Goal sampling, reward, observation assembly and action mapping live here once; the PyBullet and MuJoCo
back-ends and the real arm only move joints and report what they measure (``envs.sim.LeverSim``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import StrictInt  # workflow files: YAML's true/false are not the integers 1/0

from envs import kinematics
from envs.params import (
    ARM,
    ARM_JOINT_NAMES,
    FINGER_THICKNESS,
    GRIPPER_CLOSED,
    GRIPPER_JOINT_NAMES,
    GRIPPER_OPEN,
    HANDLE_RADIUS,
    HOME,
    LEVER_LENGTH,
    LEVER_PIVOT_HEIGHT,
)
from envs.randomization import DynamicsRandomization

OBSERVATION_SIZE = 19
STATE_SIZE = OBSERVATION_SIZE + 1
ACTION_SIZE = 4
# Feature names of the 20-dim state in docs/spec.md order (used by explanation and logging).
STATE_NAMES = (
    *(f"{j}_pos" for j in (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)),
    *(f"{j}_vel" for j in (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)),
    "lever_x",
    "lever_y",
    "lever_z",
    "ee_minus_lever_x",
    "ee_minus_lever_y",
    "ee_minus_lever_z",
    "lever_angle",
    "goal_angle",
)
ACTION_NAMES = ("delta_joint2", "delta_joint3", "delta_joint4", "gripper")
# home: the arm at its home pose; grasp: the fingers closed on the handle (half the paper's training
# episodes); reach: the gripper open just behind the handle, a start between the two (ours, see
# TaskConfig.reach_start_probability)
START_KINDS = ("home", "grasp", "reach")
REACH_STANDOFF = (0.01, 0.08)  # m behind the handle, along the gripper's axis, that a reach start is drawn in
# The paper's five test episodes (Table "Initial situations"): its |start - goal| gaps exactly, from home,
# with lever positions near to far across our range (the paper's lever stood further from its arm, so
# the initial end-effector-to-handle distances are ours: 0.07-0.17 m, largest in episodes 1 and 5 as there).
PAPER_TEST_EPISODES = (
    {"start": "home", "lever_angle": 0.6, "goal": -0.61719255, "lever_position": (0.2484, 0.0766)},
    {"start": "home", "lever_angle": 0.75, "goal": -0.81957698, "lever_position": (0.1862, -0.0377)},
    {"start": "home", "lever_angle": -0.5, "goal": 0.53069065, "lever_position": (0.1791, 0.0180)},
    {"start": "home", "lever_angle": 0.2, "goal": -0.24181838, "lever_position": (0.1934, -0.0818)},
    {"start": "home", "lever_angle": 0.55, "goal": -0.59932491, "lever_position": (0.2422, 0.0618)},
)
RESET_OPTIONS = ("start", "lever_angle", "goal", "lever_position")


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines the task; defaults are the paper's numbers and ours from docs/spec.md."""

    # workflow files: unknown keys, NaN and infinities are errors
    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    horizon: StrictInt = 100  # steps per episode (ours); success does not end an episode
    control_period: float = 0.05  # s per step (ours)
    action_scale: float = 0.1  # a_s: rad of joint change per unit action
    success_threshold: float = 0.025  # rad: reward 0 inside, -1 outside
    angle_range: float = 1.0  # start and goal angles uniform in [-angle_range, angle_range]
    min_start_goal_gap: float = 0.4  # rad: |start - goal| must exceed this
    lever_distance: tuple[float, float] = (0.18, 0.26)  # m from the robot base (ours)
    lever_bearing: tuple[float, float] = (-0.5, 0.5)  # rad about the robot base (ours)
    # episodes without a "start" option that start grasping the lever: half, as the paper trains (and as
    # the held-out episodes are drawn; the paper's five test episodes say they start home)
    grasp_start_probability: float = 0.5
    # ... and that start reaching (ours): the open gripper just behind the handle, so that what lies between
    # home and a grasp is practised too (the reward sees only the lever, which a home start rarely moves)
    reach_start_probability: float = 0.0
    randomization: DynamicsRandomization = DynamicsRandomization()  # off unless enabled

    def __post_init__(self):
        if self.horizon > 10_000:
            raise ValueError(f"horizon={self.horizon} is more than 10,000 steps (a bound against typos)")
        for name in ("horizon", "control_period", "action_scale", "success_threshold", "angle_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        if not 0 <= self.min_start_goal_gap < 2 * self.angle_range:  # else no start and goal could be drawn
            raise ValueError(
                f"min_start_goal_gap={self.min_start_goal_gap} must be at least 0 and less than "
                f"2 x angle_range={self.angle_range}"
            )
        for name in ("lever_distance", "lever_bearing"):
            low, high = getattr(self, name)
            if not low <= high:
                raise ValueError(f"{name}={getattr(self, name)} must be (low, high) with low <= high")
        for name in ("grasp_start_probability", "reach_start_probability"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}={getattr(self, name)} must be in [0, 1]")
        if self.grasp_start_probability + self.reach_start_probability > 1:
            raise ValueError(
                f"grasp_start_probability={self.grasp_start_probability} and reach_start_probability="
                f"{self.reach_start_probability} add up to more than 1"
            )


@dataclass(frozen=True)
class Episode:
    """The initial conditions of one episode."""

    lever_position: np.ndarray  # lever base (x, y, z) in the robot base frame, m
    lever_angle: float  # rad, 0 = upright, positive = tilted away from the robot
    goal: float  # rad
    start: str  # one of START_KINDS
    standoff: float = 0.0  # m: a reach start's gripper stands this far behind the handle

    @property
    def heading(self) -> float:
        """Joint 1 faces the lever: theta1 = atan2(y_lever, x_lever), about joint 1's axis, so the arm moves
        in the lever's plane (docs/spec.md)."""
        return kinematics.heading_to(self.lever_position)


REWARD_RANGE = (-1.0, 0.0)  # what compute_reward can give: the agent bounds its value targets by it


def success(error, threshold: float = TaskConfig.success_threshold):
    """Whether the lever is close enough to its goal: ``error`` (|angle - goal|, rad) under ``threshold``;
    vectorised. The env, the records and the demonstrations all judge an episode by its last step's."""
    return np.asarray(error) < threshold


def compute_reward(achieved_goal, desired_goal, threshold: float = TaskConfig.success_threshold):
    """Sparse reward, vectorised over leading dimensions: 0 on success, else -1 (``REWARD_RANGE``)."""
    error = np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal))
    return np.where(success(error[..., 0], threshold), *reversed(REWARD_RANGE)).astype(np.float32)


def handle_position(lever_position: np.ndarray, heading: float, angle: float) -> np.ndarray:
    """World position of the handle's centre for a lever whose plane faces ``heading``."""
    along = LEVER_LENGTH * math.sin(angle)
    return np.asarray(lever_position, dtype=float) + np.array(
        [
            along * math.cos(heading),
            along * math.sin(heading),
            LEVER_PIVOT_HEIGHT + LEVER_LENGTH * math.cos(angle),
        ]
    )


# The handle is a ball, so any pitch holds it; what rules a pitch out is reach, joint limits and the stick
# running into the palm. Pitches are tried nearest the preferred one first (default: from above).
_PITCHES = np.linspace(-0.4, 2.0, 49)
_STICK_CLEARANCE = 0.7  # rad between the gripper axis and the stick's outward direction


def grasp_joints(
    lever_position: np.ndarray,
    heading: float,
    angle: float,
    preferred_pitch: float = math.pi / 2,
    standoff: float = 0.0,
    margin: float = 0.05,
) -> tuple[np.ndarray, float] | None:
    """Joints 2–4 and pitch putting the end effector on the handle at lever ``angle``, or ``standoff``
    metres back from it along the gripper axis; None if no pitch can."""
    rho, z = kinematics.to_arm_plane(handle_position(lever_position, heading, angle), heading)
    stick_out = math.pi / 2 - angle  # direction pivot -> handle as an angle in the arm plane
    for pitch in sorted(_PITCHES, key=lambda p: abs(p - preferred_pitch)):
        gap = abs((-pitch - stick_out + math.pi) % (2 * math.pi) - math.pi)
        if gap < _STICK_CLEARANCE:
            continue
        back = standoff * np.array([math.cos(pitch), -math.sin(pitch)])
        q = kinematics.planar_ik(rho - back[0], z - back[1], pitch, margin)
        if q is not None:
            return q, float(pitch)
    return None


GRIPPER_ON_HANDLE = HANDLE_RADIUS + FINGER_THICKNESS / 2 - ARM.joint(GRIPPER_JOINT_NAMES[0]).xyz[1]


def initial_joints(episode: Episode) -> tuple[np.ndarray, float]:
    """Arm joints 1–4 and finger position at the start of ``episode``."""
    if episode.start == "home":
        return np.array([episode.heading, *HOME[1:]]), GRIPPER_OPEN
    if episode.start == "reach":  # as far back as drawn, or as far as the arm reaches
        for standoff in np.linspace(episode.standoff, 0.0, 8):
            reach = grasp_joints(
                episode.lever_position, episode.heading, episode.lever_angle, standoff=standoff
            )
            if reach is not None:
                return np.array([episode.heading, *reach[0]]), GRIPPER_OPEN
    grasp = grasp_joints(episode.lever_position, episode.heading, episode.lever_angle)
    assert grasp is not None, "validated episodes can always be grasped"
    return np.array(
        [episode.heading, *grasp[0]]
    ), GRIPPER_ON_HANDLE if episode.start == "grasp" else GRIPPER_OPEN


def validate_lever_position(position) -> np.ndarray:
    """The lever base as a float array, or ValueError if the arm cannot grasp it across the goal range."""
    given = position
    try:
        position = np.asarray(position, dtype=float)
    except (TypeError, ValueError):
        position = np.array([np.nan])
    if position.shape not in ((2,), (3,)) or not np.all(np.isfinite(position)):
        raise ValueError(f"lever_position must be (x, y) or (x, y, z) in metres, got {given!r}")
    if position.shape == (2,):
        position = np.append(position, 0.0)
    if abs(position[2]) > 1e-9:
        raise ValueError(f"lever_position z must be 0 (the lever stands on the table), got {position[2]}")
    heading = kinematics.heading_to(position)
    for angle in (-TaskConfig.angle_range, 0.0, TaskConfig.angle_range):
        if grasp_joints(position, heading, angle) is None:
            distance = math.hypot(position[0], position[1])
            raise ValueError(
                f"lever_position {position[:2].round(3).tolist()} (distance {distance:.3f} m) is out of "
                f"reach: the handle at {angle:+.1f} rad cannot be grasped"
            )
    return position


def sample_episode(rng: np.random.Generator, config: TaskConfig, options: dict | None = None) -> Episode:
    """Draw an episode's initial conditions; ``options`` fixes any of them (see ``RESET_OPTIONS``)."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown:
        raise ValueError(f"unknown reset option {unknown[0]!r}; expected one of {', '.join(RESET_OPTIONS)}")
    start = options.get("start")
    if start is None:  # training starts half of its episodes grasping the lever (docs/spec.md)
        start = "home"
        grasp, reach = config.grasp_start_probability, config.reach_start_probability
        if grasp > 0 or reach > 0:  # no draw at all when every episode starts home
            draw = rng.random()
            start = "grasp" if draw < grasp else "reach" if draw < grasp + reach else "home"
    if start not in START_KINDS:
        raise ValueError(f"reset option start={start!r} is not one of {', '.join(START_KINDS)}")

    if "lever_position" in options:
        position = validate_lever_position(options["lever_position"])
    else:
        distance = rng.uniform(*config.lever_distance)
        bearing = rng.uniform(*config.lever_bearing)
        position = np.array([distance * math.cos(bearing), distance * math.sin(bearing), 0.0])

    limit = config.angle_range
    for name in ("lever_angle", "goal"):
        if name in options and not -limit <= float(options[name]) <= limit:
            raise ValueError(f"reset option {name}={options[name]} is outside [-{limit}, {limit}] rad")
    lever_angle = options.get("lever_angle")
    goal = options.get("goal")
    # rejection sampling keeps start and goal uniform under the gap constraint
    while True:
        start_angle = float(lever_angle) if lever_angle is not None else rng.uniform(-limit, limit)
        goal_angle = float(goal) if goal is not None else rng.uniform(-limit, limit)
        if abs(start_angle - goal_angle) > config.min_start_goal_gap:
            break
        if lever_angle is not None and goal is not None:
            raise ValueError(
                f"reset options lever_angle={lever_angle} and goal={goal} are not more than "
                f"{config.min_start_goal_gap} rad apart"
            )
    standoff = rng.uniform(*REACH_STANDOFF) if start == "reach" else 0.0
    return Episode(position, start_angle, goal_angle, start, standoff)


def observation(
    joint_positions: np.ndarray,
    joint_velocities: np.ndarray,
    lever_position: np.ndarray,
    end_effector: np.ndarray,
    lever_angle: float,
) -> np.ndarray:
    """The 19-dim observation in docs/spec.md order (the goal is appended separately)."""
    return np.concatenate(
        [
            joint_positions,
            joint_velocities,
            lever_position,
            end_effector - lever_position,
            [lever_angle],
        ]
    ).astype(np.float32)


class NonFiniteAction(ValueError):
    """An action with a NaN or an infinity: refused before any joint moves."""


def joint_targets(
    arm_positions: np.ndarray, action: np.ndarray, config: TaskConfig
) -> tuple[np.ndarray, float]:
    """Targets for joints 2–4 (current + a_s·a, within limits) and the fingers (a4 >= 0 opens);
    ``NonFiniteAction`` for an action that is not all numbers (a NaN would otherwise close the gripper)."""
    action = np.asarray(action, dtype=float)
    if not np.all(np.isfinite(action)):
        shown = np.round(action, 3).tolist()
        raise NonFiniteAction(f"the policy's action {shown} is not finite: no joint moved")
    action = np.clip(action, -1.0, 1.0)
    targets = np.clip(
        arm_positions[1:4] + config.action_scale * action[:3],
        kinematics.ARM_LOWER,
        kinematics.ARM_UPPER,
    )
    return targets, GRIPPER_OPEN if action[3] >= 0 else GRIPPER_CLOSED
