"""How a command stops. SIGTERM and SIGHUP stop it as Ctrl-C does: ``timeout``, systemd and ``docker stop``
send SIGTERM, a closed terminal or SSH session SIGHUP. Each raises ``KeyboardInterrupt`` in the main thread,
so every path that Ctrl-C takes (torque off, runs marked KILLED, the resume line) runs for them too, and the
command exits with the shell's code for the signal (128 + its number: 130, 143, 129). Its temporary folders
are removed however it ends."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
from pathlib import Path

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_received = signal.SIGINT  # what a KeyboardInterrupt stands for when no handler saw a signal


def stop_like_ctrl_c() -> None:
    """Install the handlers (in the main thread, before the command runs). A signal the command was started
    ignoring stays ignored: ``nohup`` ignores SIGHUP, a shell's background job SIGINT, on purpose."""
    for number in STOP_SIGNALS:
        if signal.getsignal(number) is not signal.SIG_IGN:
            signal.signal(number, _stop)


def _stop(number: int, frame) -> None:
    global _received
    _received = signal.Signals(number)
    # the cleanup the interrupt starts (turning the torque off, ending runs) must not be cut short by a
    # second SIGTERM or SIGHUP, as systemd and terminals send them; a second Ctrl-C still interrupts it
    for other in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(other, signal.SIG_IGN)
    raise KeyboardInterrupt(f"stopped by {_received.name}")


def exit_code() -> int:
    """The exit code of a command stopped by the last stop signal (130 for Ctrl-C)."""
    return 128 + _received


def name() -> str:
    """How the command was stopped, for its last line: "interrupted" for Ctrl-C, else the signal."""
    return "interrupted" if _received == signal.SIGINT else f"stopped by {_received.name}"


SCRATCH_PREFIX = "lever-flow-"


def _remove_left_behind() -> None:
    """The scratch folders of commands that were killed (kill -9 removes nothing): those whose PID is gone."""
    for folder in Path(tempfile.gettempdir()).glob(f"{SCRATCH_PREFIX}*-*"):
        pid = folder.name.removeprefix(SCRATCH_PREFIX).split("-")[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(folder, ignore_errors=True)
        except PermissionError:  # another user's, alive
            pass


@contextlib.contextmanager
def scratch_directory():
    """Every temporary folder the command makes (its own and its libraries'), in one folder removed however
    the command ends: a stop signal can land between a folder's creation and the code that would remove it."""
    _remove_left_behind()
    scratch = tempfile.mkdtemp(prefix=f"{SCRATCH_PREFIX}{os.getpid()}-")
    tempfile.tempdir = scratch  # this process only: children keep $TMPDIR (Ray's socket paths are short)
    try:
        yield scratch
    finally:
        tempfile.tempdir = None
        shutil.rmtree(scratch, ignore_errors=True)
