"""What goes wrong at the hardware boundary, said in one line naming the port, the servo and what failed."""

from __future__ import annotations

import errno

import serial


class HardwareError(Exception):
    """A port, servo or sensor failed; the message names which and how."""


def open_serial(port: str, baud: int, what: str) -> serial.Serial:
    """Open ``port`` for ourselves alone (an exclusive lock), or say clearly why not."""
    try:
        return serial.Serial(port, baud, timeout=0.05, exclusive=True)
    except serial.SerialException as error:
        raise HardwareError(port_problem(port, what, error)) from None


def port_problem(port: str, what: str, error: Exception) -> str:
    code = getattr(error, "errno", None)
    text = str(error)
    if code == errno.ENOENT or "No such file" in text:
        return f"{what}: no serial port {port} (is it plugged in? check the port in the hardware config)"
    if code in (errno.EBUSY, errno.EAGAIN) or "busy" in text.lower() or "lock" in text.lower():
        return f"{what}: serial port {port} is busy (another program has it open)"
    if code == errno.EACCES or "Permission denied" in text:
        return f"{what}: no permission to open {port} (add your user to the 'dialout' group)"
    return f"{what}: cannot open {port}: {text}"
