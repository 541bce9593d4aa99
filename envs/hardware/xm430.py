"""The Dynamixel XM430-W350-T as both sides of the bus see it: control table, units, the gripper's gearing.

Facts from the ROBOTIS e-Manual (XM430-W350, its control table); the driver and the emulator both read them
here, so the emulator cannot drift from what the driver expects.
"""

from __future__ import annotations

import math

from envs.params import ARM_JOINT_NAMES

MODEL_NUMBER = 1020
# The OpenMANIPULATOR-X bus: joint1..joint4, then the gripper.
SERVO_IDS = (11, 12, 13, 14, 15)
SERVO_NAMES = (*ARM_JOINT_NAMES, "gripper")
BAUD_RATE = 1_000_000

# control table: address -> size in bytes
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE_VERSION = 6
ADDR_ID = 7
ADDR_BAUD_RATE = 8
ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR = 70
ADDR_BUS_WATCHDOG = 98  # 1..127 x 20 ms without an instruction: the servo stops; 0 off; -1 (255) tripped
ADDR_GOAL_PWM = 100  # the goal values, from here through goal position, are read-only once it trips
ADDR_GOAL_CURRENT = 102
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_MOVING = 122
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
CONTROL_TABLE_SIZE = 147  # through the last RAM item the XM430 has before its indirect area
EEPROM_END = 64  # addresses below are EEPROM: writable only with torque off
BAUD_RATE_CODE = 3  # 1 Mbps, as the OpenMANIPULATOR-X is configured

BUS_WATCHDOG_UNIT = 0.02  # s per unit of Bus Watchdog
BUS_WATCHDOG_MAX = 127
BUS_WATCHDOG_TRIPPED = 0xFF  # -1: it stopped the servo; cleared by writing 0

POSITION_MODE = 3
CURRENT_BASED_POSITION_MODE = 5  # the gripper's mode: grips with a limited current
# Present velocity then present position: one contiguous block, read in one sync read.
STATE_ADDRESS = ADDR_PRESENT_VELOCITY
STATE_LENGTH = 8

STEPS_PER_TURN = 4096
CENTRE = 2048  # raw position of 0 rad
VELOCITY_UNIT = 0.229 * 2 * math.pi / 60  # rad/s per raw unit (0.229 rpm)

# ROBOTIS's OpenMANIPULATOR-X code drives the gripper with finger metres = -0.015 x servo radians
# (robotis_manipulator's tool "coefficient": actuator value = joint value / coefficient).
GRIPPER_METRES_PER_RAD = -0.015

# Hardware Error Status bits (address 70)
HARDWARE_ERRORS = {
    0: "input voltage error",
    2: "overheating",
    3: "motor encoder error",
    4: "electrical shock",
    5: "overload",
}
ALERT_BIT = 0x80  # set in a status packet's error byte while a hardware error stands


def rad_to_raw(angle: float) -> int:
    return int(round(angle * STEPS_PER_TURN / (2 * math.pi))) + CENTRE


def raw_to_rad(raw: int) -> float:
    return (raw - CENTRE) * 2 * math.pi / STEPS_PER_TURN


def signed32(value: int) -> int:
    """A 4-byte register's unsigned value as the signed number it holds."""
    return value - (1 << 32) if value >= 1 << 31 else value


def finger_to_servo(metres: float) -> float:
    """The gripper servo's angle (rad) that puts each finger at ``metres``."""
    return metres / GRIPPER_METRES_PER_RAD


def servo_to_finger(angle: float) -> float:
    return angle * GRIPPER_METRES_PER_RAD


def describe_hardware_error(status: int) -> str:
    names = [name for bit, name in HARDWARE_ERRORS.items() if status & (1 << bit)]
    return ", ".join(names) or f"status 0x{status:02x}"
