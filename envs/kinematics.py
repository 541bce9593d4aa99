"""Analytic kinematics of the OpenMANIPULATOR-X in numpy: forward kinematics and planar inverse kinematics.

Joints 2–4 turn about parallel horizontal axes, so once joint 1 has set the arm's vertical plane the rest
is a planar three-link chain. In that plane we use (rho, z): rho along the arm's heading, z up. The pitch
``psi`` is the angle of the gripper axis below horizontal (psi = q2 + q3 + q4).
"""

from __future__ import annotations

import math

import numpy as np

from envs.params import ARM, ARM_JOINT_NAMES, END_EFFECTOR_LINK

_J1, _J2, _J3, _J4 = (ARM.joint(n) for n in ARM_JOINT_NAMES)
_EE = next(j for j in ARM.joints if j.child == END_EFFECTOR_LINK)

SHOULDER = (
    _J1.xyz[0] + _J2.xyz[0],
    _J1.xyz[2] + _J2.xyz[2],
)  # joint2 axis in the arm plane (rho, z)
UPPER_ARM = (_J3.xyz[0], _J3.xyz[2])  # joint2 -> joint3 at q = 0: (0.024, 0.128)
FOREARM = _J4.xyz[0]  # joint3 -> joint4: 0.124
WRIST = _EE.xyz[0]  # joint4 -> end effector: 0.126
UPPER_ARM_LENGTH = math.hypot(*UPPER_ARM)
UPPER_ARM_OFFSET = math.atan2(UPPER_ARM[0], UPPER_ARM[1])  # 0.1853 rad forward of the joint2 axis' up
ARM_LOWER = np.array([_J2.lower, _J3.lower, _J4.lower])
ARM_UPPER = np.array([_J2.upper, _J3.upper, _J4.upper])


def _pitch_direction(angle: float) -> np.ndarray:
    """Unit vector (rho, z) of a link pitched ``angle`` below horizontal (rotation about +y)."""
    return np.array([math.cos(angle), -math.sin(angle)])


def planar_points(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions (rho, z) of joint2, joint3, joint4 and the end effector for joints 2–4 = q[1:4]."""
    _, q2, q3, q4 = q[:4]
    shoulder = np.array(SHOULDER)
    c, s = math.cos(q2), math.sin(q2)
    elbow = shoulder + np.array([UPPER_ARM[0] * c + UPPER_ARM[1] * s, -UPPER_ARM[0] * s + UPPER_ARM[1] * c])
    wrist = elbow + FOREARM * _pitch_direction(q2 + q3)
    tip = wrist + WRIST * _pitch_direction(q2 + q3 + q4)
    return shoulder, elbow, wrist, tip


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """End-effector position (x, y, z) in the robot base frame for joints 1–4 (rad)."""
    rho, z = planar_points(np.asarray(q, dtype=float))[3]
    heading = float(q[0])
    # joint1's origin is offset 0.012 m along x *before* the rotation: the plane's rho axis starts there
    offset = _J1.xyz[0]
    rho_from_axis = rho - offset
    return np.array([offset + rho_from_axis * math.cos(heading), rho_from_axis * math.sin(heading), z])


def heading_to(point) -> float:
    """Joint 1's angle that turns the arm's vertical plane through ``point`` (x, y in the base frame). The
    plane holds joint 1's axis, which stands in front of the base frame's origin: atan2 about the origin
    would leave the point up to 6 mm aside of the plane the arm moves in."""
    return math.atan2(float(point[1]), float(point[0]) - _J1.xyz[0])


def to_arm_plane(point: np.ndarray, heading: float) -> tuple[float, float]:
    """A point (x, y, z) in the base frame as (rho, z) in the arm plane at joint1 = ``heading``."""
    offset = _J1.xyz[0]
    dx, dy = point[0] - offset, point[1]
    return offset + dx * math.cos(heading) + dy * math.sin(heading), float(point[2])


def planar_ik(rho: float, z: float, pitch: float, margin: float = 0.0) -> np.ndarray | None:
    """Joints 2–4 (elbow up) that put the end effector at (rho, z) with the given pitch.

    Returns None when the point is out of reach or a joint would leave its limits (less ``margin``).
    """
    wrist = np.array([rho, z]) - WRIST * _pitch_direction(pitch)
    to_wrist = wrist - np.array(SHOULDER)
    distance = float(np.hypot(*to_wrist))
    cos_inner = (UPPER_ARM_LENGTH**2 + distance**2 - FOREARM**2) / (2 * UPPER_ARM_LENGTH * distance)
    if distance < 1e-9 or abs(cos_inner) > 1.0:
        return None
    upper_angle = math.atan2(to_wrist[1], to_wrist[0]) + math.acos(cos_inner)  # elbow above the line
    q2 = (math.pi / 2 - UPPER_ARM_OFFSET) - upper_angle
    elbow = np.array(SHOULDER) + UPPER_ARM_LENGTH * np.array([math.cos(upper_angle), math.sin(upper_angle)])
    forearm = wrist - elbow
    q3 = -math.atan2(forearm[1], forearm[0]) - q2
    q4 = pitch - q2 - q3
    q = np.array([q2, q3, q4])
    q = (q + math.pi) % (2 * math.pi) - math.pi
    if np.any(q < ARM_LOWER + margin) or np.any(q > ARM_UPPER - margin):
        return None
    return q
