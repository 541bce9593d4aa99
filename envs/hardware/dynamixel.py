"""Our driver of the arm's servo bus over ROBOTIS's official ``dynamixel_sdk`` (Protocol 2.0).

Ping, configure, one sync read of present velocity and position for all servos, one sync write of goal
positions, torque on and off; every failure is a ``HardwareError`` naming the port and the servo.
"""

from __future__ import annotations

import contextlib
import fcntl
import termios
import time

import dynamixel_sdk as sdk
import numpy as np
import serial

from envs.hardware import xm430
from envs.hardware.errors import HardwareError, port_problem

# A lost or late status packet happens on any bus (and on an emulator sharing busy CPUs): a sync read is
# tried this many times before a servo counts as silent; at the SDK's 34 ms timeout that is ~0.1 s, two
# control periods.
STATUS_ATTEMPTS = 3
# At connect nothing is moving, so a servo gets longer to answer its ping: a bus (or an emulator on a busy
# machine) that is late by up to this many seconds still connects.
PING_TIMEOUT = 2.0


# what pyserial raises from a port that has vanished under it (an unplugged U2D2: EIO)
PORT_FAILURES = (OSError, serial.SerialException, termios.error)


class DynamixelBus:
    """The servos ``ids`` (named ``names``) on ``port``; positions in rad, velocities in rad/s."""

    def __init__(self, port: str, baud: int, ids: tuple[int, ...], names: tuple[str, ...]) -> None:
        self.port, self.ids, self.names = port, ids, dict(zip(ids, names))
        self._port = sdk.PortHandler(port)
        self._packets = sdk.PacketHandler(2.0)
        try:
            self._port.setBaudRate(baud)
        except serial.SerialException as error:
            raise HardwareError(port_problem(port, "servo bus (U2D2)", error)) from None
        try:  # the SDK does not lock the port: a second program on the bus would garble both
            fcntl.flock(self._port.ser.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._port.closePort()
            raise HardwareError(
                f"servo bus (U2D2): serial port {port} is busy (another program has it open)"
            ) from None
        self._goal = sdk.GroupSyncWrite(self._port, self._packets, xm430.ADDR_GOAL_POSITION, 4)

    @contextlib.contextmanager
    def _port_failures(self, doing: str):
        """The port itself failing (not a servo) while ``doing``: one HardwareError naming the port."""
        try:
            yield
        except PORT_FAILURES as error:
            reason = getattr(error, "strerror", None) or (error.args[-1] if error.args else error)
            raise PortFailure(
                f"servo bus on {self.port} failed during {doing}: {reason} (is the U2D2 still plugged in?)"
            ) from None

    def _servo(self, servo_id: int) -> str:
        return f"servo {servo_id} ({self.names[servo_id]}) on {self.port}"

    def _check(self, servo_id: int, result: int, error: int, doing: str, alert_ok: bool = False) -> None:
        if result != sdk.COMM_SUCCESS:
            raise HardwareError(
                f"{self._servo(servo_id)} does not answer {doing}: {self._packets.getTxRxResult(result)}"
            )
        if error & xm430.ALERT_BIT and not alert_ok:
            raise HardwareError(
                f"{self._servo(servo_id)} reports a hardware error: {self.hardware_error(servo_id)}"
            )
        if error & ~xm430.ALERT_BIT:
            raise HardwareError(
                f"{self._servo(servo_id)} refused {doing}: {self._packets.getRxPacketError(error)}"
            )

    def hardware_error(self, servo_id: int) -> str:
        try:
            status, result, _ = self._packets.read1ByteTxRx(self._port, servo_id, xm430.ADDR_HARDWARE_ERROR)
        except PORT_FAILURES:
            return "unreadable"
        return xm430.describe_hardware_error(status) if result == sdk.COMM_SUCCESS else "unreadable"

    def ping_all(self, timeout: float = PING_TIMEOUT) -> None:
        """Every servo answers (asked again until ``timeout`` s have passed) and is an XM430-W350."""
        for servo_id in self.ids:
            deadline = time.monotonic() + timeout
            asked = 0
            with self._port_failures("ping"):
                while True:
                    model, result, error = self._packets.ping(self._port, servo_id)
                    asked += 1
                    if result == sdk.COMM_SUCCESS or time.monotonic() > deadline:
                        break
                    self._port.clearPort()  # drop a late answer before asking again
                if asked > 1:  # a late bus answers the pings it missed after the one taken: drop those too
                    self._drain()
            self._check(servo_id, result, error, "ping")
            if model != xm430.MODEL_NUMBER:
                raise HardwareError(
                    f"{self._servo(servo_id)} is model {model}, not an XM430-W350 ({xm430.MODEL_NUMBER})"
                )

    def _drain(self, quiet: float = 0.05) -> None:
        """Drop what arrives until the line has been quiet for ``quiet`` s."""
        while True:
            time.sleep(quiet)
            if not self._port.ser.in_waiting:
                return
            self._port.clearPort()

    def write1(self, servo_id: int, address: int, value: int, doing: str, alert_ok: bool = False) -> None:
        """Write one byte; a lost status packet is asked again (the same write twice is the same write).
        ``alert_ok``: a servo in hardware error that took the write has done it (its torque is off)."""
        with self._port_failures(f"{doing} of servo {servo_id} ({self.names[servo_id]})"):
            for _ in range(STATUS_ATTEMPTS):
                result, error = self._packets.write1ByteTxRx(self._port, servo_id, address, value)
                if result == sdk.COMM_SUCCESS:
                    break
                self._drain()  # the late answer, if it comes, is not the next write's
        self._check(servo_id, result, error, doing, alert_ok)

    def set_torque(self, on: bool) -> None:
        for servo_id in self.ids:
            self.write1(servo_id, xm430.ADDR_TORQUE_ENABLE, int(on), f"torque {'on' if on else 'off'}")

    def set_bus_watchdog(self, seconds: float) -> None:
        """Every servo stops by itself after ``seconds`` without an instruction (0: never); also clears
        a watchdog that tripped before (a host that died)."""
        units = round(seconds / xm430.BUS_WATCHDOG_UNIT)
        for servo_id in self.ids:
            self.write1(servo_id, xm430.ADDR_BUS_WATCHDOG, units, "bus watchdog")

    def torque_off_best_effort(self) -> list[str]:
        """Torque off (and then its bus watchdog) on every servo that still answers; the problems, for the
        report (never raises)."""
        # an interrupted transaction (Ctrl-C inside the SDK) leaves the port marked in use: take it back
        self._port.is_using = False
        problems = []
        for servo_id in self.ids:
            try:
                self.write1(servo_id, xm430.ADDR_TORQUE_ENABLE, 0, "torque off", alert_ok=True)
                self.write1(servo_id, xm430.ADDR_BUS_WATCHDOG, 0, "bus watchdog off", alert_ok=True)
            except PortFailure as error:  # no servo after this one can be reached either
                rest = self.ids[self.ids.index(servo_id) :]
                problems.append(f"{error}; servos {', '.join(map(str, rest))} not reached")
                break
            except HardwareError as error:
                problems.append(str(error))
        return problems

    def read_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Present positions (rad) and velocities (rad/s) of all servos, in one sync read (retried when a
        status packet is lost; a servo's error byte is never retried away)."""
        for attempt in range(STATUS_ATTEMPTS):
            try:
                with self._port_failures("sync read"):
                    return self._sync_read()
            except _LostStatus as lost:
                if attempt == STATUS_ATTEMPTS - 1:
                    raise HardwareError(str(lost)) from None
                with self._port_failures("sync read"):
                    self._port.clearPort()  # drop what is left of the late answers before asking again
        raise AssertionError("unreachable")

    def _sync_read(self) -> tuple[np.ndarray, np.ndarray]:
        count = len(self.ids)
        result = self._packets.syncReadTx(
            self._port, xm430.STATE_ADDRESS, xm430.STATE_LENGTH, list(self.ids), count, False
        )
        if result != sdk.COMM_SUCCESS:
            raise HardwareError(
                f"servo bus on {self.port}: sync read failed: {self._packets.getTxRxResult(result)}"
            )
        positions, velocities = np.zeros(count), np.zeros(count)
        for i, servo_id in enumerate(self.ids):  # the SDK's reader, keeping each servo's error byte
            data, result, error = self._packets.readRx(self._port, servo_id, xm430.STATE_LENGTH)
            if result != sdk.COMM_SUCCESS:
                reason = self._packets.getTxRxResult(result)
                raise _LostStatus(f"{self._servo(servo_id)} does not answer sync read: {reason}")
            self._check(servo_id, result, error, "sync read")
            raw = bytes(data)
            velocities[i] = xm430.signed32(int.from_bytes(raw[0:4], "little")) * xm430.VELOCITY_UNIT
            positions[i] = xm430.raw_to_rad(xm430.signed32(int.from_bytes(raw[4:8], "little")))
        return positions, velocities

    def write_goals(self, angles: np.ndarray) -> None:
        """Goal positions (rad) of all servos, in one sync write (no reply on the bus)."""
        self._goal.clearParam()
        for servo_id, angle in zip(self.ids, angles):
            self._goal.addParam(
                servo_id, list((xm430.rad_to_raw(float(angle)) % (1 << 32)).to_bytes(4, "little"))
            )
        with self._port_failures("sync write of goal positions"):
            result = self._goal.txPacket()
        if result != sdk.COMM_SUCCESS:
            raise HardwareError(
                f"servo bus on {self.port}: sync write failed: {self._packets.getTxRxResult(result)}"
            )

    def close(self) -> None:
        if self._port.is_open:
            with contextlib.suppress(*PORT_FAILURES):  # a vanished port is closed all the same
                self._port.closePort()


class PortFailure(HardwareError):
    """The bus's port itself failed: no servo on it can be reached."""


class _LostStatus(Exception):
    """A servo's status packet did not arrive in time (the message names the servo)."""
