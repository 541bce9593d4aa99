"""The 3D scene of a recorded state: where every shape of the arm and the lever is, from ``envs/params.py``.

Poses are (rotation quaternion x, y, z, w; position) in the robot base frame, found by walking a model's
joints from its root link (joints are listed parent first, and have no rotation at zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lever_flow.envs.kinematics import heading_to
from lever_flow.envs.params import ARM, ARM_JOINT_NAMES, GRIPPER_JOINT_NAMES, LEVER, Box, Model, Sphere
from lever_flow.envs.task import STATE_NAMES

Pose = tuple[np.ndarray, np.ndarray]  # quaternion (x, y, z, w), position
_ARM_JOINTS = [(name, STATE_NAMES.index(f"{name}_pos")) for name in (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)]
_LEVER_JOINT = LEVER.joints[0].name


def _axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    return np.array([*(axis / np.linalg.norm(axis) * math.sin(angle / 2)), math.cos(angle / 2)])


def _multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``a`` after ``b`` (Hamilton product, x y z w)."""
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _rotate(q: np.ndarray, v) -> np.ndarray:
    u, w = q[:3], q[3]
    v = np.asarray(v, dtype=float)
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def link_poses(model: Model, positions: dict[str, float], root: Pose) -> dict[str, Pose]:
    """Every link's pose for the given joint positions (missing joints at zero; mimics follow)."""
    poses = {model.links[0].name: root}
    for joint in model.joints:
        rotation, position = poses[joint.parent]
        position = position + _rotate(rotation, joint.xyz)
        value = positions.get(joint.name, positions.get(joint.mimic, 0.0))
        if joint.kind == "revolute":
            rotation = _multiply(rotation, _axis_angle(joint.axis, value))
        elif joint.kind == "prismatic":
            position = position + _rotate(rotation, np.asarray(joint.axis, dtype=float) * value)
        poses[joint.child] = (rotation, position)
    return poses


@dataclass
class Shapes:
    """A model's shapes at one state: boxes (centre, half size, rotation, colour) and spheres."""

    box_centers: list[np.ndarray]
    box_half_sizes: list[np.ndarray]
    box_rotations: list[np.ndarray]
    box_colors: list[tuple[float, ...]]
    sphere_centers: list[np.ndarray]
    sphere_radii: list[float]
    sphere_colors: list[tuple[float, ...]]


def shapes(model: Model, poses: dict[str, Pose]) -> Shapes:
    out = Shapes([], [], [], [], [], [], [])
    for link in model.links:
        rotation, position = poses[link.name]
        for shape in link.shapes:
            center = position + _rotate(rotation, shape.xyz)
            if isinstance(shape, Box):
                out.box_centers.append(center)
                out.box_half_sizes.append(np.asarray(shape.size) / 2)
                out.box_rotations.append(rotation)
                out.box_colors.append(link.rgba)
            elif isinstance(shape, Sphere):
                out.sphere_centers.append(center)
                out.sphere_radii.append(shape.radius)
                out.sphere_colors.append(link.rgba)
    return out


_UPRIGHT = np.array([0.0, 0.0, 0.0, 1.0])


def arm_poses(state: np.ndarray) -> dict[str, Pose]:
    """The arm's links at a 20-dim state (joints 1-4 and both fingers), robot base at the origin."""
    positions = {name: float(state[i]) for name, i in _ARM_JOINTS}
    return link_poses(ARM, positions, (_UPRIGHT, np.zeros(3)))


def lever_poses(lever_position: np.ndarray, lever_angle: float) -> dict[str, Pose]:
    """The lever's links: its base at ``lever_position``, its plane the arm's (docs/spec.md)."""
    heading = heading_to(lever_position)
    root = (_axis_angle((0, 0, 1), heading), np.asarray(lever_position, dtype=float))
    return link_poses(LEVER, {_LEVER_JOINT: lever_angle}, root)
