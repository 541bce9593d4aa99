"""The lever's potentiometer, read from the Arduino over pyserial (docs/hardware.md's line protocol).

The Arduino streams ``L,<millis>,<adc>\\r\\n`` at 100 Hz and answers ``?`` with ``ID,lever-flow-lever,1``.
A reader thread keeps the latest reading, so the control loop never waits on the serial port.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import serial

from envs.hardware.errors import HardwareError, open_serial
from envs.params import LEVER_LIMIT

IDENTITY = "ID,lever-flow-lever,1"
IDENTIFY = b"?\n"
ADC_MAX = 1023
LINE_PERIOD = 0.01  # s: the sketch's 100 Hz
# rad past the lever's mechanical stops that a reading may lie (calibration and play); further is a fault
STOP_MARGIN = 0.1


@dataclass(frozen=True)
class Reading:
    millis: int  # the Arduino's clock when it sampled
    adc: int  # 0..1023
    received: float  # time.monotonic() when the line arrived


def parse_line(line: str) -> Reading | None:
    """A reading from one line of the stream; None for anything else (an ID reply, noise, half a line)."""
    parts = line.strip().split(",")
    if len(parts) != 3 or parts[0] != "L":
        return None
    try:
        millis, adc = int(parts[1]), int(parts[2])
    except ValueError:
        return None
    if not 0 <= adc <= ADC_MAX:
        return None
    return Reading(millis, adc, time.monotonic())


def adc_to_angle(adc: float, adc_zero: float, rad_per_count: float) -> float:
    """Calibration: the lever angle (rad, 0 upright) of a potentiometer reading."""
    return (adc - adc_zero) * rad_per_count


def angle_to_adc(angle: float, adc_zero: float, rad_per_count: float) -> int:
    """The reading a lever at ``angle`` gives (the emulator's potentiometer)."""
    return int(min(ADC_MAX, max(0, round(angle / rad_per_count + adc_zero))))


class LeverSensor:
    """The Arduino on ``port``: opened, identified, then read continuously in the background."""

    def __init__(self, port: str, baud: int, adc_zero: float, rad_per_count: float) -> None:
        self.port = port
        self._calibration = (adc_zero, rad_per_count)
        self._serial = open_serial(port, baud, "lever sensor (Arduino)")
        self._serial.reset_input_buffer()  # what piled up before we opened is old news
        self._latest: Reading | None = None
        self._identified = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read_lines, name="lever-sensor", daemon=True)
        self._thread.start()

    def _read_lines(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            try:
                buffer += self._serial.read(self._serial.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError):
                return  # port gone or closed: the watchdog sees the silence
            *lines, buffer = buffer.split(b"\n")
            for raw in lines:
                line = raw.decode("ascii", errors="replace").strip()
                if line == IDENTITY:
                    self._identified.set()
                reading = parse_line(line)
                if reading is not None:
                    self._latest = reading

    def identify(self, timeout: float) -> None:
        """Ask the Arduino who it is and wait for its first reading; an Uno resets when its port opens,
        so it may take a moment."""
        deadline = time.monotonic() + timeout
        while not self._identified.is_set():
            if time.monotonic() > deadline:
                raise HardwareError(
                    f"lever sensor on {self.port}: no '{IDENTITY}' reply to '?' within {timeout:g} s "
                    "(is firmware/lever_sensor flashed, and is this the Arduino's port?)"
                )
            self._serial.write(IDENTIFY)
            self._identified.wait(0.25)
        while self._latest is None:
            if time.monotonic() > deadline:
                raise HardwareError(f"lever sensor on {self.port} answers but sends no readings")
            time.sleep(LINE_PERIOD)

    def angle(self, max_age: float) -> float:
        """The latest lever angle, rad; HardwareError if no reading arrived within ``max_age`` s."""
        reading = self._latest
        age = time.monotonic() - reading.received if reading is not None else float("inf")
        if age > max_age:
            silent = f"silent for {age:.2f} s" if reading is not None else "has sent no reading"
            raise HardwareError(f"lever sensor on {self.port} {silent} (watchdog limit {max_age:g} s)")
        angle = adc_to_angle(reading.adc, *self._calibration)
        if abs(angle) > LEVER_LIMIT + STOP_MARGIN:
            raise HardwareError(
                f"lever sensor on {self.port} reads {angle:+.2f} rad (ADC {reading.adc}), past the lever's "
                f"stops at +-{LEVER_LIMIT:g} rad: a sensor fault (check wiring, adc_zero and rad_per_count)"
            )
        return angle

    def send(self, line: str) -> None:
        """A command line to the sensor (the emulator also takes ``P,<x>,<y>,<angle>``: place the lever)."""
        self._serial.write(line.encode("ascii") + b"\n")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)  # its reads time out within 0.05 s
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass  # a vanished port is closed all the same
