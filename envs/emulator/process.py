"""The emulator as a child process (``lever-flow emulate``), as the deploy stage and the tests run it."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import tempfile
import threading

from envs.hardware.errors import HardwareError
from envs.hardware.robot import HardwareConfig
from envs.reality import NOMINAL

START_TIMEOUT = 60.0  # s for the emulator to load MuJoCo and open its ports


class EmulatorProcess:
    """Start ``lever-flow emulate``; ``config`` is the hardware config with the emulator's ports in it.

    The child runs in its own session, so a Ctrl-C meant for the deploy reaches the deploy alone, which
    then turns the torque off on a bus that is still there; ``stop()`` ends the child, and so does the
    end of this process, however it ends (``--exit-with-parent``).
    """

    def __init__(
        self,
        config: HardwareConfig,
        faults: tuple[str, ...] = (),
        late: float = 0.0,
        reality: str = NOMINAL.name,
    ) -> None:
        command = [sys.executable, "-m", "lever_flow.cli", "emulate", "--adc-zero", str(config.adc_zero)]
        command += ["--rad-per-count", repr(config.rad_per_count), "--late", repr(late), "--exit-with-parent"]
        command += ["--reality", reality]
        for fault in faults:
            command += ["--fault", fault]
        self.process = subprocess.Popen(
            command,
            # its temporary folders inside this process's (the command's scratch folder, removed however
            # the command ends), so that nothing of an emulator killed outright stays behind
            env={**os.environ, "TMPDIR": tempfile.gettempdir()},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._ports = threading.Event()
        threading.Thread(target=self._drain, name="emulator-output", daemon=True).start()
        try:
            self.config = self._with_ports(config)
        except BaseException:
            self.stop()  # never leave a half-started emulator behind
            raise

    def _with_ports(self, config: HardwareConfig) -> HardwareConfig:
        """``config`` with the ports the emulator prints first: ``dynamixel: <path>``, ``lever: <path>``."""
        self._ports.wait(START_TIMEOUT)
        ports = dict(line.split(": ", 1) for line in self.lines[:2] if ": " in line)
        if set(ports) != {"dynamixel", "lever"}:
            raise HardwareError(f"the emulator did not start: {' | '.join(self.lines[-5:]) or 'no output'}")
        return dataclasses.replace(config, dynamixel_port=ports["dynamixel"], lever_port=ports["lever"])

    def _drain(self) -> None:
        """Keep everything it says (torque changes, faults); the first two lines are its ports."""
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            if len(self.lines) == 2:
                self._ports.set()
        self._ports.set()  # it ended: whoever waits stops waiting

    def log(self) -> str:
        return "\n".join(self.lines) + "\n"

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
