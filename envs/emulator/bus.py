"""Five emulated XM430s on one bus: their control tables, and the answers to ping, read, write, sync read
and sync write, as status packets with the error byte a real servo would send."""

from __future__ import annotations

import time

from envs.emulator import protocol2 as p2
from envs.hardware import xm430

# registers the servo itself owns: a write to them is an access error
_READ_ONLY = (
    range(xm430.ADDR_MODEL_NUMBER, xm430.ADDR_ID),
    range(xm430.ADDR_HARDWARE_ERROR, xm430.ADDR_HARDWARE_ERROR + 1),
    range(xm430.ADDR_MOVING, xm430.CONTROL_TABLE_SIZE),
)


class Servo:
    """One XM430's control table; ``silent`` servos answer nothing (unplugged, or a broken wire)."""

    def __init__(self, servo_id: int) -> None:
        self.servo_id = servo_id
        self.table = bytearray(xm430.CONTROL_TABLE_SIZE)
        self.set(xm430.ADDR_MODEL_NUMBER, xm430.MODEL_NUMBER, 2)
        self.set(xm430.ADDR_FIRMWARE_VERSION, 46, 1)
        self.set(xm430.ADDR_ID, servo_id, 1)
        self.set(xm430.ADDR_BAUD_RATE, xm430.BAUD_RATE_CODE, 1)
        self.set(xm430.ADDR_OPERATING_MODE, xm430.POSITION_MODE, 1)
        self.set(xm430.ADDR_GOAL_POSITION, xm430.CENTRE, 4)
        self.silent = False
        self.last_instruction = time.monotonic()  # when an instruction packet last reached it

    def get(self, address: int, size: int) -> int:
        return int.from_bytes(self.table[address : address + size], "little")

    def set(self, address: int, value: int, size: int) -> None:
        self.table[address : address + size] = (value % (1 << (8 * size))).to_bytes(size, "little")

    @property
    def torque(self) -> bool:
        return bool(self.table[xm430.ADDR_TORQUE_ENABLE])

    @property
    def goal(self) -> float:
        return xm430.raw_to_rad(xm430.signed32(self.get(xm430.ADDR_GOAL_POSITION, 4)))

    def measure(self, position: float, velocity: float) -> None:
        """What the encoder reads now (rad, rad/s)."""
        self.set(xm430.ADDR_PRESENT_POSITION, xm430.rad_to_raw(position), 4)
        self.set(xm430.ADDR_PRESENT_VELOCITY, int(round(velocity / xm430.VELOCITY_UNIT)), 4)

    def watch(self, now: float) -> float | None:
        """The Bus Watchdog: with the torque on and no instruction for longer than it allows, the servo
        stops where it is and its goal values turn read-only; returns the silence (s) when it trips now."""
        setting = self.table[xm430.ADDR_BUS_WATCHDOG]
        silence = now - self.last_instruction
        if not self.torque or not 0 < setting <= xm430.BUS_WATCHDOG_MAX:
            return None
        if silence <= setting * xm430.BUS_WATCHDOG_UNIT:
            return None
        self.table[xm430.ADDR_GOAL_POSITION : xm430.ADDR_GOAL_POSITION + 4] = self.table[
            xm430.ADDR_PRESENT_POSITION : xm430.ADDR_PRESENT_POSITION + 4
        ]
        self.table[xm430.ADDR_BUS_WATCHDOG] = xm430.BUS_WATCHDOG_TRIPPED
        return silence

    @property
    def watchdog_tripped(self) -> bool:
        return self.table[xm430.ADDR_BUS_WATCHDOG] == xm430.BUS_WATCHDOG_TRIPPED

    def fail(self, hardware_error: int) -> None:
        """A hardware error: the servo drops its torque and flags every status packet until rebooted."""
        self.table[xm430.ADDR_HARDWARE_ERROR] = hardware_error
        self.table[xm430.ADDR_TORQUE_ENABLE] = 0

    @property
    def error_byte(self) -> int:
        return xm430.ALERT_BIT if self.table[xm430.ADDR_HARDWARE_ERROR] else 0

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if address + length > len(self.table):
            return p2.ERROR_ACCESS, b""
        return 0, bytes(self.table[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Apply a write; returns the error number (0 when done)."""
        touched = range(address, address + len(data))
        if address + len(data) > len(self.table) or any(a in r for r in _READ_ONLY for a in touched):
            return p2.ERROR_ACCESS
        if address < xm430.EEPROM_END and self.torque:
            return p2.ERROR_ACCESS  # EEPROM is locked while the torque is on
        if address == xm430.ADDR_TORQUE_ENABLE and data[0] and self.error_byte:
            return p2.ERROR_ACCESS  # no torque until the hardware error is cleared
        goals = range(xm430.ADDR_GOAL_PWM, xm430.ADDR_GOAL_POSITION + 4)
        if self.watchdog_tripped and any(a in goals for a in touched):
            return p2.ERROR_DATA_RANGE  # the e-Manual's answer to a goal while the watchdog has tripped
        if address == xm430.ADDR_BUS_WATCHDOG and data[0] not in (0, *range(1, xm430.BUS_WATCHDOG_MAX + 1)):
            return p2.ERROR_DATA_RANGE
        self.table[address : address + len(data)] = data
        return 0


class Bus:
    """Answers instruction packets the way servos on a real bus do."""

    def __init__(self, servos: dict[int, Servo]) -> None:
        self.servos = servos

    def _answering(self, servo_id: int) -> Servo | None:
        servo = self.servos.get(servo_id)
        return servo if servo is not None and not servo.silent else None

    def handle(self, packet: p2.Packet) -> bytes:
        """The status packets the bus sends back for ``packet`` (empty for broadcasts and silence)."""
        broadcast = packet.servo_id == p2.BROADCAST_ID
        now = time.monotonic()
        for servo in self.servos.values():  # every instruction reaches every servo's watchdog
            servo.last_instruction = now
        if not packet.crc_ok:
            servo = self._answering(packet.servo_id)
            return p2.status(servo.servo_id, p2.ERROR_CRC | servo.error_byte) if servo else b""
        params = packet.params
        if packet.instruction == p2.SYNC_READ:
            address, length = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            out = b""
            for servo_id in params[4:]:  # each servo answers in the order it was named
                servo = self._answering(servo_id)
                if servo is not None:
                    error, data = servo.read(address, length)
                    out += p2.status(servo_id, error | servo.error_byte, data)
            return out
        if packet.instruction == p2.SYNC_WRITE:
            address, length = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            for at in range(4, len(params), length + 1):
                servo = self._answering(params[at])
                if servo is not None:
                    servo.write(address, params[at + 1 : at + 1 + length])
            return b""
        targets = sorted(self.servos) if broadcast else [packet.servo_id]
        out = b""
        for servo_id in targets:
            servo = self._answering(servo_id)
            if servo is None:
                continue
            reply = self._instruction(servo, packet.instruction, params)
            if not broadcast or packet.instruction == p2.PING:  # only a broadcast ping is answered
                out += reply
        return out

    @staticmethod
    def _instruction(servo: Servo, instruction: int, params: bytes) -> bytes:
        alert = servo.error_byte
        if instruction == p2.PING:
            info = servo.read(xm430.ADDR_MODEL_NUMBER, 2)[1] + bytes(
                [servo.table[xm430.ADDR_FIRMWARE_VERSION]]
            )
            return p2.status(servo.servo_id, alert, info)
        if instruction == p2.READ:
            if len(params) != 4:
                return p2.status(servo.servo_id, p2.ERROR_DATA_LENGTH | alert)
            error, data = servo.read(
                int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            )
            return p2.status(servo.servo_id, error | alert, data)
        if instruction == p2.WRITE:
            if len(params) < 3:
                return p2.status(servo.servo_id, p2.ERROR_DATA_LENGTH | alert)
            error = servo.write(int.from_bytes(params[0:2], "little"), params[2:])
            return p2.status(servo.servo_id, error | servo.error_byte)
        return p2.status(servo.servo_id, p2.ERROR_INSTRUCTION | alert)
