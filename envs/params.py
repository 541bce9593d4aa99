"""The one source of truth for the physical models: OpenMANIPULATOR-X arm and the lever.

Arm kinematics, inertias, limits and actuator figures are ROBOTIS's published values (its e-Manual for
the OpenMANIPULATOR-X and the XM430-W350); geometry is our own simple boxes, and everything about the lever
is ours (docs/spec.md). The URDF files under ``envs/assets`` are generated from this module
(``python -m envs.urdf``), and the analytic kinematics read their joint origins from here, so
nothing is written down twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Box:
    size: Vec3
    xyz: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Sphere:
    radius: float
    xyz: Vec3 = (0.0, 0.0, 0.0)


Shape = Box | Sphere


@dataclass(frozen=True)
class Inertial:
    """Mass, centre of mass (link frame) and inertia about the COM: ixx ixy ixz iyy iyz izz."""

    mass: float
    com: Vec3
    inertia: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class Link:
    name: str
    inertial: Inertial
    shapes: tuple[Shape, ...] = ()
    rgba: tuple[float, float, float, float] = (0.75, 0.75, 0.78, 1.0)
    friction: float | None = None  # contact friction coefficient; None keeps the engine default


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str  # "revolute" | "prismatic" | "fixed"
    parent: str
    child: str
    xyz: Vec3
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 0.0  # N·m or N: the actuator's force limit
    velocity: float = 0.0  # rad/s or m/s
    friction: float = 0.0  # Coulomb friction, N·m
    damping: float = 0.0  # viscous damping, N·m·s/rad
    mimic: str | None = None  # coupled to this joint, multiplier 1


@dataclass(frozen=True)
class Model:
    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...] = field(default=())

    def joint(self, name: str) -> Joint:
        return next(j for j in self.joints if j.name == name)


def _box_inertia(mass: float, size: Vec3) -> tuple[float, float, float]:
    x, y, z = size
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def _solid_box(mass: float, size: Vec3) -> Inertial:
    """A uniform box standing on its link frame's origin."""
    ixx, iyy, izz = _box_inertia(mass, size)
    return Inertial(mass, (0.0, 0.0, size[2] / 2), (ixx, 0.0, 0.0, iyy, 0.0, izz))


# --- OpenMANIPULATOR-X (ROBOTIS) -------------------------------------------------------------------

XM430_STALL_TORQUE = 4.1  # N·m at 12 V
XM430_MAX_SPEED = 4.8  # rad/s, 46 rpm no-load
GRIPPER_FORCE = 5.0  # N per finger (ours: current-based position mode, enough to pinch the handle)
GRIPPER_SPEED = 0.1  # m/s per finger (ours)
FINGER_FRICTION = 1.2  # ours: rubber-like pads
# The gripper servo's reflected inertia at each finger (ROBOTIS's MuJoCo model carries it as joint
# armature). Engines without armature add it to the finger's mass: a 1 g finger alone cannot hold a grip
# force against a contact in PyBullet's solver.
GRIPPER_ARMATURE = 0.02  # kg
# Servo models as ROBOTIS's own MuJoCo model of the arm has them: position servos of stiffness 50 N·m/rad,
# critically damped, with rotor inertia (armature) and friction at each arm joint.
ARM_SERVO_KP = 50.0  # N·m/rad
ARM_ARMATURE = 0.1  # kg·m²
ARM_FRICTIONLOSS = 0.1  # N·m
GRIPPER_SERVO_KP = 2000.0  # N/m (ours): stiff enough that a closing gripper pinches with its full force

ARM_JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4")
GRIPPER_JOINT_NAMES = ("gripper_left_joint", "gripper_right_joint")
END_EFFECTOR_LINK = "end_effector_link"

HOME = (0.0, -1.0, 0.7, 0.3)  # ROBOTIS's named home pose, rad
# rad (ours): the arm's reset has reached a start pose when every arm joint is this close to it, so a deploy's
# episode starts up to this far off (the joints sag under gravity too)
START_POSE_TOLERANCE = 0.03
GRIPPER_OPEN = 0.019  # m, finger joint position
GRIPPER_CLOSED = -0.010

FINGER_THICKNESS = 0.004  # m, along the closing direction (y)
FINGER_LENGTH = 0.050  # m, along the gripper axis (x) from the finger joint origin
FINGER_HEIGHT = 0.020

_FINGER_INERTIAL = Inertial(1.0e-3, (0.0, 0.0, 0.0), (1e-6, 0.0, 0.0, 1e-6, 0.0, 1e-6))
_GREY = (0.75, 0.75, 0.78, 1.0)
_DARK = (0.25, 0.25, 0.28, 1.0)


def _servo(name: str, parent: str, child: str, xyz: Vec3, axis: Vec3, lower: float, upper: float) -> Joint:
    """A revolute joint driven by an XM430-W350."""
    return Joint(
        name, "revolute", parent, child, xyz, axis, lower, upper, XM430_STALL_TORQUE, XM430_MAX_SPEED
    )


def _finger(name: str, child: str, xyz: Vec3, axis: Vec3, mimic: str | None = None) -> Joint:
    """A prismatic finger on link5; both fingers are driven by the gripper servo."""
    return Joint(
        name,
        "prismatic",
        "link5",
        child,
        xyz,
        axis,
        GRIPPER_CLOSED,
        GRIPPER_OPEN,
        GRIPPER_FORCE,
        GRIPPER_SPEED,
        mimic=mimic,
    )


def _finger_link(name: str) -> Link:
    size = (FINGER_LENGTH, FINGER_THICKNESS, FINGER_HEIGHT)
    return Link(name, _FINGER_INERTIAL, (Box(size, (FINGER_LENGTH / 2, 0.0, 0.0)),), friction=FINGER_FRICTION)


ARM = Model(
    name="open_manipulator_x",
    links=(
        Link(
            "link1",
            Inertial(
                7.9119962e-02,
                (3.0876154e-04, 0.0, -1.2176461e-04),
                (1.2505234e-05, 0.0, -1.7855208e-07, 2.1898364e-05, 0.0, 1.9267361e-05),
            ),
            (Box((0.060, 0.050, 0.017), (0.012, 0.0, 0.0085)),),
            _DARK,
        ),
        Link(
            "link2",
            Inertial(
                9.8406837e-02,
                (-3.0184870e-04, 5.4043684e-04, 0.047433464),
                (
                    3.4543422e-05,
                    -1.6031095e-08,
                    -3.8375155e-07,
                    3.2689329e-05,
                    2.8511935e-08,
                    1.8850320e-05,
                ),
            ),
            (Box((0.030, 0.040, 0.060), (0.0, 0.0, 0.030)),),
        ),
        Link(
            "link3",
            Inertial(
                1.3850917e-01,
                (1.0308393e-02, 3.7743363e-04, 1.0170197e-01),
                (
                    3.3055381e-04,
                    -9.7940978e-08,
                    -3.8505711e-05,
                    3.4290447e-04,
                    -1.5717516e-06,
                    6.0346498e-05,
                ),
            ),
            (
                Box((0.022, 0.030, 0.128), (0.0, 0.0, 0.064)),
                Box((0.046, 0.030, 0.022), (0.012, 0.0, 0.128)),
            ),
        ),
        Link(
            "link4",
            Inertial(
                1.3274562e-01,
                (9.0909590e-02, 3.8929816e-04, 2.2413279e-04),
                (
                    3.0654178e-05,
                    -1.2764155e-06,
                    -2.6874417e-07,
                    2.4230292e-04,
                    1.1559550e-08,
                    2.5155057e-04,
                ),
            ),
            (Box((0.100, 0.030, 0.022), (0.062, 0.0, 0.0)),),
        ),
        Link(
            "link5",
            Inertial(
                1.4327573e-01,
                (4.4206755e-02, 3.6839985e-07, 8.9142216e-03),
                (8.0870749e-05, 0.0, -1.0157896e-06, 7.5980465e-05, 0.0, 9.3127351e-05),
            ),
            (Box((0.066, 0.050, 0.030), (0.045, 0.0, 0.0)),),
            _DARK,
        ),
        _finger_link("gripper_left_link"),
        _finger_link("gripper_right_link"),
        # A massless frame in ROBOTIS's model; engines want a mass, so a negligible one.
        Link(
            END_EFFECTOR_LINK,
            Inertial(1.0e-6, (0.0, 0.0, 0.0), (1e-10, 0.0, 0.0, 1e-10, 0.0, 1e-10)),
        ),
    ),
    # fmt: off
    joints=(
        _servo("joint1", "link1", "link2", (0.012, 0.0, 0.017), (0, 0, 1), -math.pi, math.pi),
        _servo("joint2", "link2", "link3", (0.0, 0.0, 0.0595), (0, 1, 0), -1.5, 1.5),
        _servo("joint3", "link3", "link4", (0.024, 0.0, 0.128), (0, 1, 0), -1.5, 1.4),
        _servo("joint4", "link4", "link5", (0.124, 0.0, 0.0), (0, 1, 0), -1.7, 1.97),
        _finger("gripper_left_joint", "gripper_left_link", (0.0817, 0.021, 0.0), (0, 1, 0)),
        _finger(
            "gripper_right_joint",
            "gripper_right_link",
            (0.0817, -0.021, 0.0),
            (0, -1, 0),
            mimic="gripper_left_joint",
        ),
        Joint("end_effector_joint", "fixed", "link5", END_EFFECTOR_LINK, (0.126, 0.0, 0.0)),
    ),
    # fmt: on
)

# --- The lever (ours) ------------------------------------------------------------------------------
# A stick on a post, turning about the base frame's y axis; the base frame's x axis points away from the
# robot, so a positive angle tilts the stick away from the arm. The handle is a ball the fingers pinch:
# two point contacts, so the gripper can hold it at any pitch while the stick turns.

LEVER_PIVOT_HEIGHT = 0.05  # m above the table
LEVER_LENGTH = 0.10  # m, pivot to handle centre
LEVER_STICK_WIDTH = 0.012  # m, square section
LEVER_STICK_MASS = 0.020  # kg
HANDLE_RADIUS = 0.020  # m, large enough that both fingers reach it though the arm plane sits up to 6 mm aside
HANDLE_MASS = 0.010  # kg
LEVER_LIMIT = 1.3  # rad either side of upright
# Coulomb friction at the axis: above the ~0.02 N·m of gravity at ±1.3 rad, so a released lever stays put.
LEVER_FRICTION = 0.05  # N·m
LEVER_DAMPING = 0.01  # N·m·s/rad
HANDLE_FRICTION = 1.2
_LEVER_BASE_SIZE = (0.040, 0.060, LEVER_PIVOT_HEIGHT - 0.015)  # post under the axis


def lever_inertial(length: float = LEVER_LENGTH, mass_scale: float = 1.0) -> Inertial:
    """Stick (box) plus handle (solid ball) as one rigid body, about its own centre of mass.

    ``length`` (pivot to handle) and ``mass_scale`` let dynamics randomisation vary the same lever.
    """
    stick_mass, handle_mass = LEVER_STICK_MASS * mass_scale, HANDLE_MASS * mass_scale
    stick_z, handle_z = length / 2, length
    mass = stick_mass + handle_mass
    com_z = (stick_mass * stick_z + handle_mass * handle_z) / mass
    sxx, syy, szz = _box_inertia(stick_mass, (LEVER_STICK_WIDTH, LEVER_STICK_WIDTH, length))
    ball = 0.4 * handle_mass * HANDLE_RADIUS**2
    # parallel-axis shift of both parts to the common centre of mass (offsets along z only)
    shift = stick_mass * (stick_z - com_z) ** 2 + handle_mass * (handle_z - com_z) ** 2
    return Inertial(
        mass, (0.0, 0.0, com_z), (sxx + ball + shift, 0.0, 0.0, syy + ball + shift, 0.0, szz + ball)
    )


LEVER = Model(
    name="lever",
    links=(
        Link(
            "lever_base",
            _solid_box(0.5, _LEVER_BASE_SIZE),
            (Box(_LEVER_BASE_SIZE, (0.0, 0.0, _LEVER_BASE_SIZE[2] / 2)),),
            (0.55, 0.35, 0.2, 1.0),
        ),
        Link(
            "lever_link",
            lever_inertial(),
            (
                Box(
                    (LEVER_STICK_WIDTH, LEVER_STICK_WIDTH, LEVER_LENGTH),
                    (0.0, 0.0, LEVER_LENGTH / 2),
                ),
                Sphere(HANDLE_RADIUS, (0.0, 0.0, LEVER_LENGTH)),
            ),
            (0.85, 0.2, 0.15, 1.0),
            friction=HANDLE_FRICTION,
        ),
    ),
    joints=(
        Joint(
            "lever_joint",
            "revolute",
            "lever_base",
            "lever_link",
            (0.0, 0.0, LEVER_PIVOT_HEIGHT),
            (0, 1, 0),
            -LEVER_LIMIT,
            LEVER_LIMIT,
            0.0,
            10.0,
            LEVER_FRICTION,
            LEVER_DAMPING,
        ),
    ),
)
