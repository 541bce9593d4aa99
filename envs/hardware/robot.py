"""The real OpenMANIPULATOR-X and its lever sensor behind one small interface (in the spirit of LeRobot's
``Robot``): connect, observe, act, disconnect — with the safety rules enforced here, below any policy.

Safety: every limit in ``HardwareConfig`` is checked when it is made; a goal that is not a number is refused,
every other is clipped to ``max_step`` from the measured position and then, last, to the joint limits; a
servo that does not answer or reports a hardware error, a lever sensor silent for longer than
``lever_timeout``, or one that reads the lever past its mechanical stops, makes the arm hold where it is and
raises ``HardwareError``; ``disconnect`` turns the
torque off and closes both ports, and runs on every way out (``with Robot(...)``, exceptions, Ctrl-C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.hardware import xm430
from envs.hardware.dynamixel import DynamixelBus
from envs.hardware.errors import HardwareError
from envs.hardware.lever_sensor import ADC_MAX, LeverSensor
from envs.params import ARM, ARM_JOINT_NAMES, GRIPPER_CLOSED, GRIPPER_OPEN, XM430_MAX_SPEED


@dataclass(frozen=True)
class HardwareConfig:
    """Ports, calibration, the measured lever position and the safety limits of one lab's set-up."""

    # workflow files: unknown keys, NaN and infinities are errors
    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    dynamixel_port: str = "/dev/ttyUSB0"  # the U2D2
    dynamixel_baud: int = xm430.BAUD_RATE
    servo_ids: tuple[int, int, int, int, int] = xm430.SERVO_IDS  # joint1..joint4, gripper
    lever_port: str = "/dev/ttyACM0"  # the Arduino Uno
    lever_baud: int = 115_200
    lever_position: tuple[float, float] = (0.22, 0.0)  # m, lever base in the robot base frame (measured)
    adc_zero: float = ADC_MAX / 2  # potentiometer reading with the lever upright
    rad_per_count: float = math.radians(270) / ADC_MAX  # a 270-degree potentiometer across 0..1023
    max_step: float = 0.1  # rad: largest change of an arm joint's goal per command
    reset_step: float = 0.04  # rad per control period while moving to an episode's start pose
    lever_timeout: float = 0.1  # s without a lever reading before the watchdog stops the arm
    identify_timeout: float = 3.0  # s for the Arduino to answer '?' (an Uno reboots when its port opens)
    placement_tolerance: float = 0.03  # rad: how close the lever must be to an episode's start angle
    placement_timeout: float = 120.0  # s the operator has to put the lever there
    bus_watchdog: float = 0.5  # s without an instruction before the servos stop by themselves (XM430's)

    def __post_init__(self):
        for name in ("dynamixel_port", "lever_port"):
            if not getattr(self, name):
                raise ValueError(f"{name} is empty: name the serial port")
        for name in ("dynamixel_baud", "lever_baud"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        ids = self.servo_ids
        if len(set(ids)) != len(ids) or not all(0 <= i <= MAX_ID for i in ids):
            raise ValueError(f"servo_ids={self.servo_ids} must be 5 different Dynamixel IDs (0..{MAX_ID})")
        if not all(math.isfinite(v) for v in self.lever_position):
            raise ValueError(f"lever_position={self.lever_position} must be finite")
        if not 0 <= self.adc_zero <= ADC_MAX:  # also refuses nan
            raise ValueError(f"adc_zero={self.adc_zero} is not a reading (0..{ADC_MAX})")
        if not math.isfinite(self.rad_per_count) or self.rad_per_count == 0:  # negative: a reversed pot
            raise ValueError(f"rad_per_count={self.rad_per_count} must be finite and not 0")
        for name, bound in BOUNDS.items():
            value = getattr(self, name)
            if not 0 < value <= bound:  # also refuses nan
                raise ValueError(f"{name}={value} must be positive and at most {bound:g}")
        if self.bus_watchdog < xm430.BUS_WATCHDOG_UNIT:  # it would round to 0: no watchdog
            unit = xm430.BUS_WATCHDOG_UNIT
            raise ValueError(f"bus_watchdog={self.bus_watchdog} s must be at least {unit} s")
        if self.reset_step > self.max_step:
            raise ValueError(f"reset_step={self.reset_step} must not exceed max_step={self.max_step}")

    def check_control_period(self, control_period: float) -> None:
        """ValueError unless a servo can follow ``max_step`` in one ``control_period`` (a larger step is a
        goal the servo lags behind, so the step limit would no longer bound how far the arm moves) and the
        bus watchdog outlasts two periods."""
        if self.bus_watchdog < 2 * control_period:
            raise ValueError(
                f"bus_watchdog={self.bus_watchdog} s must be at least two control periods "
                f"({2 * control_period:g} s), or the servos stop between two commands"
            )
        reachable = XM430_MAX_SPEED * control_period
        if self.max_step > reachable:
            raise ValueError(
                f"max_step={self.max_step} rad is more than an XM430 can turn in one control period "
                f"({XM430_MAX_SPEED:g} rad/s x {control_period:g} s = {reachable:.3g} rad)"
            )


MAX_ID = 252  # the largest Dynamixel ID (253 and up are reserved, 254 broadcasts)
# upper bounds of the limits (a watchdog that waits seconds, or a step of a turn, is no limit at all)
BOUNDS = {
    "max_step": 0.5,  # rad per command; also bound by the servo's speed (check_control_period)
    "reset_step": 0.5,  # rad per control period
    "lever_timeout": 1.0,  # s
    "identify_timeout": 60.0,  # s
    "placement_tolerance": 0.2,  # rad
    "placement_timeout": 3600.0,  # s
    "bus_watchdog": xm430.BUS_WATCHDOG_MAX * xm430.BUS_WATCHDOG_UNIT,  # s: the register's range
}


@dataclass(frozen=True)
class RobotState:
    positions: np.ndarray  # (5,) rad: joint1..joint4, gripper servo
    velocities: np.ndarray  # (5,) rad/s
    lever_angle: float  # rad


def _limits() -> tuple[np.ndarray, np.ndarray]:
    arm = [ARM.joint(name) for name in ARM_JOINT_NAMES]
    gripper = sorted(xm430.finger_to_servo(m) for m in (GRIPPER_CLOSED, GRIPPER_OPEN))
    return np.array([*(j.lower for j in arm), gripper[0]]), np.array([*(j.upper for j in arm), gripper[1]])


LOWER, UPPER = _limits()  # servo goals never leave these (the gripper's in servo radians)


def safe_goals(goals: np.ndarray, measured: np.ndarray, max_step: float) -> np.ndarray:
    """``goals`` for the arm joints within ``max_step`` of ``measured``, then all within the joint limits:
    the limits' clip comes last, so nothing after it can move a goal past them. HardwareError for a goal
    that is not a number (nothing is sent)."""
    goals = np.array(goals, dtype=float)
    if not np.all(np.isfinite(goals)):
        bad = int(np.flatnonzero(~np.isfinite(goals))[0])
        name = xm430.SERVO_NAMES[bad]
        raise HardwareError(f"refused a goal of {goals[bad]} rad for {name}: nothing was sent")
    goals[:4] = np.clip(goals[:4], measured[:4] - max_step, measured[:4] + max_step)
    return np.clip(goals, LOWER, UPPER)


class Robot:
    def __init__(self, config: HardwareConfig) -> None:
        self.config = config
        self.bus: DynamixelBus | None = None
        self.sensor: LeverSensor | None = None
        self._measured: np.ndarray | None = None

    def connect(self) -> None:
        """Open both ports, check every servo and the sensor, and hold the arm where it stands."""
        c = self.config
        try:
            self.bus = DynamixelBus(c.dynamixel_port, c.dynamixel_baud, c.servo_ids, xm430.SERVO_NAMES)
            self.bus.ping_all()
            self.bus.set_torque(False)  # the operating mode lives in EEPROM
            for servo_id in c.servo_ids[:4]:
                self.bus.write1(servo_id, xm430.ADDR_OPERATING_MODE, xm430.POSITION_MODE, "operating mode")
            gripper_mode = xm430.CURRENT_BASED_POSITION_MODE
            self.bus.write1(c.servo_ids[4], xm430.ADDR_OPERATING_MODE, gripper_mode, "operating mode")
            self.sensor = LeverSensor(c.lever_port, c.lever_baud, c.adc_zero, c.rad_per_count)
            self.sensor.identify(c.identify_timeout)
            self.bus.set_bus_watchdog(0)  # clear one that tripped when a host died
            self._measured, _ = self.bus.read_state()
            self.bus.write_goals(self._measured)  # torque on without a jump
            self.bus.set_torque(True)
            # from now on the servos stop by themselves if this host goes silent (kill -9, a hang)
            self.bus.set_bus_watchdog(c.bus_watchdog)
        except BaseException:
            self.disconnect()
            raise

    def observe(self) -> RobotState:
        """Servo positions and velocities and the lever angle; the watchdog stops the arm if anything is
        silent or in error."""
        try:
            positions, velocities = self.bus.read_state()
            self._measured = positions
            angle = self.sensor.angle(self.config.lever_timeout)
        except HardwareError:
            self.hold()
            raise
        return RobotState(positions, velocities, angle)

    def act(self, goals: np.ndarray) -> np.ndarray:
        """Send servo goals (rad) made safe; returns what was sent."""
        safe = safe_goals(goals, self._measured, self.config.max_step)
        self.bus.write_goals(safe)
        return safe

    def hold(self) -> None:
        """Goals = the last measured positions, on every servo that still listens."""
        if self.bus is not None and self._measured is not None:
            try:
                self.bus.write_goals(self._measured)
            except HardwareError:
                pass

    def disconnect(self) -> list[str]:
        """Torque off, both ports closed; safe to call twice, and it always finishes. Returns what could not
        be done (each a line naming the servo)."""
        problems = []
        try:
            if self.bus is not None:
                problems = self.bus.torque_off_best_effort()
                self.bus.close()
        finally:
            self.bus = None
            if self.sensor is not None:
                self.sensor.close()
                self.sensor = None
        return problems

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()
