"""The emulator: the servo bus and the lever sensor on two pseudo-terminals, MuJoCo behind them in real time.

Goal positions drive MuJoCo's position actuators (a servo without torque holds its last target: the
emulator does not model a limp arm); present position and velocity are MuJoCo's joints; the lever's
potentiometer reading is its angle through the inverse of the configured calibration, streamed at 100 Hz.
Faults for tests and drills: a silent sensor, a servo hardware error, a servo that stops answering.
"""

from __future__ import annotations

import os
import re
import select
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from envs.emulator import protocol2 as p2
from envs.emulator.bus import Bus, Servo
from envs.hardware import xm430
from envs.hardware.lever_sensor import ADC_MAX, IDENTITY, LINE_PERIOD, angle_to_adc
from envs.hardware.robot import HardwareConfig
from envs.kinematics import heading_to
from envs.mujoco_sim import MuJoCoSim
from envs.params import GRIPPER_CLOSED, GRIPPER_OPEN, HOME
from envs.reality import NOMINAL, RealityProfile
from envs.task import TaskConfig

FAULT_KINDS = ("lever-silent", "lever-rail", "servo-error", "servo-silent")
PARENT_CHECK_PERIOD = 0.2  # s between checks that the parent still lives (exit_with_parent)
OVERHEATING = 1 << 2  # the hardware error an injected servo fault reports
_FAULT = re.compile(r"^(?P<kind>[a-z-]+)(?::(?P<id>\d+))?(?:@(?P<after>\d+(?:\.\d*)?))?$")


@dataclass(frozen=True)
class Fault:
    """``KIND[:ID][@SECONDS]``: from the start, or SECONDS after the arm's torque first goes on."""

    kind: str
    servo_id: int | None = None
    after: float | None = None

    @classmethod
    def parse(cls, text: str, servo_ids: tuple[int, ...] = xm430.SERVO_IDS) -> Fault:
        match = _FAULT.match(text.strip())
        if match is None or match["kind"] not in FAULT_KINDS:
            raise ValueError(
                f"fault {text!r}: expected KIND[:ID][@SECONDS], KIND one of {', '.join(FAULT_KINDS)}"
            )
        servo_id = int(match["id"]) if match["id"] else None
        if (servo_id is None) == match["kind"].startswith("servo"):
            raise ValueError(
                f"fault {text!r}: servo faults name a servo ID (e.g. servo-error:13), others do not"
            )
        if servo_id is not None and servo_id not in servo_ids:
            raise ValueError(f"fault {text!r}: no servo {servo_id} on the bus (IDs {list(servo_ids)})")
        return cls(match["kind"], servo_id, float(match["after"]) if match["after"] else None)


def _open_pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)  # bytes pass untouched: no echo, no line discipline
    os.set_blocking(master, False)  # with no one reading the port, its buffer fills: drop, never block
    return master, slave, os.ttyname(slave)


def _send(fd: int, data: bytes) -> None:
    try:
        os.write(fd, data)
    except BlockingIOError:
        pass  # a full buffer is a port no one reads, as a real line would lose it


class Emulator:
    """Serve until ``stop()``; ``dynamixel_path`` and ``lever_path`` are the ports to open."""

    def __init__(
        self,
        config: HardwareConfig | None = None,
        faults: tuple[Fault, ...] = (),
        log=print,
        late: float = 0.0,
        exit_with_parent: bool = False,
        reality: RealityProfile = NOMINAL,
        control_period: float = TaskConfig.control_period,
    ) -> None:
        config = config or HardwareConfig()
        # another arm than the model (envs/reality.py): its physics in MuJoCo, its latency on the bus port,
        # its lever sensor's error in the readings; whole steps late are whole control periods
        self.reality, self._rng = reality, np.random.default_rng()
        self._goal_delay = reality.action_delay_steps * control_period
        self.config, self.faults, self.log = config, list(faults), log
        # the deploy that started it: when it dies (kill -9), its emulator must not serve on as an orphan
        self.parent = os.getppid() if exit_with_parent else None
        if not 0 <= late < 60:  # also refuses nan
            raise ValueError(f"late={late} must be at least 0 and under 60 s")
        self.late = late  # s it answers nothing after opening its ports, as an emulator on a busy machine
        self.sim = MuJoCoSim(reality=reality)
        x, y = config.lever_position
        heading = heading_to((x, y))
        self.sim.reset(np.array([x, y, 0.0]), heading, 0.0, np.array([heading, *HOME[1:]]), GRIPPER_OPEN)
        self.servos = {servo_id: Servo(servo_id) for servo_id in config.servo_ids}
        self.bus = Bus(self.servos)
        for servo, goal in zip(self.servos.values(), self._servo_angles()[0]):
            servo.set(xm430.ADDR_GOAL_POSITION, xm430.rad_to_raw(goal), 4)
        self._measure()
        self._decoder = p2.Decoder()
        self._lever_buffer = b""
        self._dxl, self._dxl_slave, self.dynamixel_path = _open_pty()
        self._lever, self._lever_slave, self.lever_path = _open_pty()
        self._torque_since: float | None = None
        self._torque_seen = {servo_id: False for servo_id in self.servos}
        self._lever_silent = False
        self._lever_rail = False  # the potentiometer's wiper lost contact: the ADC reads the supply rail
        self._replies: list[tuple[float, bytes]] = []  # status packets held in the U2D2, with when they go
        self._goals: list[tuple[float, np.ndarray]] = []  # actuator targets, with when they were set
        self._held = self.sim.data.ctrl[:5].copy()  # the targets the servos hold
        self._running = True

    # --- physics ----------------------------------------------------------------------------------
    def _servo_angles(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.sim.state()
        positions = np.array([*s.joint_positions[:4], xm430.finger_to_servo(s.joint_positions[4])])
        velocities = np.array([*s.joint_velocities[:4], xm430.finger_to_servo(s.joint_velocities[4])])
        return positions, velocities

    def _measure(self) -> None:
        for servo, position, velocity in zip(self.servos.values(), *self._servo_angles()):
            servo.measure(position, velocity)

    def _targets(self, now: float) -> np.ndarray:
        """The actuator targets: goal positions of servos with torque on (a servo without holds its last),
        as they were the profile's whole steps ago."""
        targets = self._held = self._held.copy()
        servos = list(self.servos.values())
        for i, servo in enumerate(servos[:4]):
            if servo.torque:
                targets[i] = servo.goal
        if servos[4].torque:
            targets[4] = np.clip(xm430.servo_to_finger(servos[4].goal), GRIPPER_CLOSED, GRIPPER_OPEN)
        if not self._goal_delay:
            return targets
        self._goals.append((now, targets))
        while len(self._goals) > 1 and self._goals[1][0] <= now - self._goal_delay:
            self._goals.pop(0)
        return self._goals[0][1]

    # --- the two ports ----------------------------------------------------------------------------
    def _on_bus_bytes(self, data: bytes) -> None:
        for packet in self._decoder.feed(data):
            reply = self.bus.handle(packet)
            if reply and self.reality.command_latency:  # the U2D2's FTDI holds it for its latency timer
                due = time.monotonic() + self.reality.command_delay(self._rng)
                if self._replies:  # in the order they were sent
                    due = max(due, self._replies[-1][0])
                self._replies.append((due, reply))
            elif reply:
                _send(self._dxl, reply)
        self._report_torque()

    def _send_due_replies(self, now: float) -> None:
        while self._replies and self._replies[0][0] <= now:
            _send(self._dxl, self._replies.pop(0)[1])

    def _on_lever_bytes(self, data: bytes) -> None:
        if self._lever_silent:
            return
        self._lever_buffer += data
        *lines, self._lever_buffer = self._lever_buffer.split(b"\n")
        for raw in lines:
            line = raw.decode("ascii", errors="replace").strip()
            if line == "?":
                _send(self._lever, (IDENTITY + "\r\n").encode())
            elif line.startswith("P,"):  # emulator only: place the lever (base x, y and angle)
                try:
                    x, y, angle = (float(v) for v in line[2:].split(","))
                except ValueError:
                    continue  # like the sketch, ignore what it cannot read
                self.sim.place_lever(np.array([x, y, 0.0]), heading_to((x, y)), angle)

    def _send_lever_line(self, now: float) -> None:
        if self._lever_silent:
            return
        c = self.config
        signal = self.reality.lever_signal(self.sim.state().lever_angle, self._rng)
        adc = ADC_MAX if self._lever_rail else angle_to_adc(signal, c.adc_zero, c.rad_per_count)
        _send(self._lever, f"L,{int(now * 1000) % 2**32},{adc}\r\n".encode())

    def _report_torque(self) -> None:
        for servo_id, servo in self.servos.items():
            if servo.torque != self._torque_seen[servo_id]:
                self._torque_seen[servo_id] = servo.torque
                self.log(f"torque {servo_id} {'on' if servo.torque else 'off'}")
                if servo.torque and self._torque_since is None:
                    self._torque_since = time.monotonic()

    def _apply_faults(self, torque_time: float | None) -> None:
        """Start every fault whose time has come (``torque_time``: s since the torque first went on)."""
        for fault in list(self.faults):
            due = fault.after is None or (torque_time is not None and torque_time >= fault.after)
            if not due:
                continue
            self.faults.remove(fault)
            if fault.kind == "lever-silent":
                self._lever_silent = True
            elif fault.kind == "lever-rail":
                self._lever_rail = True
            elif fault.kind == "servo-silent":
                self.servos[fault.servo_id].silent = True
            else:
                self.servos[fault.servo_id].fail(OVERHEATING)
                self._report_torque()
            self.log(f"fault {fault.kind}{f':{fault.servo_id}' if fault.servo_id else ''} now")

    # --- the loop ---------------------------------------------------------------------------------
    def serve(self, on_ready: Callable[[], None] | None = None) -> None:
        """Answer both ports and step the physics in real time until ``stop()``."""
        if on_ready is not None:
            on_ready()
        if self.late:  # what arrives meanwhile waits in the ports, to be answered late
            time.sleep(self.late)
        self._apply_faults(None)  # the faults from the start
        dt = self.sim.model.opt.timestep
        start = time.monotonic()
        simulated = 0.0
        next_line = next_parent_check = start
        while self._running:
            now = time.monotonic()
            due = min(next_line, start + simulated + dt, *(when for when, _ in self._replies[:1]))
            wait = max(0.0, due - now)
            readable, _, _ = select.select([self._dxl, self._lever], [], [], wait)
            for fd in readable:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    continue
                (self._on_bus_bytes if fd == self._dxl else self._on_lever_bytes)(data)
            now = time.monotonic()
            self._send_due_replies(now)
            steps = 0
            while start + simulated + dt <= now and steps < 50:  # catch up, but never spiral
                self.sim.substep(self._targets(start + simulated))
                simulated += dt
                steps += 1
            if steps:
                self._measure()
            if start + simulated + dt <= now:  # too far behind: real time wins over simulated time
                simulated = now - start
            if now >= next_line:
                self._send_lever_line(now)
                next_line = max(next_line + LINE_PERIOD, now - LINE_PERIOD)
            if self.faults:
                self._apply_faults(None if self._torque_since is None else now - self._torque_since)
            for servo_id, servo in self.servos.items():
                silence = servo.watch(now)
                if silence is not None:
                    self.log(f"bus watchdog {servo_id}: stopped after {silence:.2f} s without an instruction")
            if self.parent is not None and now >= next_parent_check:
                next_parent_check = now + PARENT_CHECK_PERIOD
                if os.getppid() != self.parent:  # re-parented: the process that started it is gone
                    self.log(f"parent {self.parent} is gone: stopping")
                    return

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        for fd in (self._dxl, self._dxl_slave, self._lever, self._lever_slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.sim.close()
