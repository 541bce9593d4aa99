"""How a command stops. SIGTERM and SIGHUP stop it as Ctrl-C does: ``timeout``, systemd and ``docker stop``
send SIGTERM, a closed terminal or SSH session SIGHUP. Each raises ``KeyboardInterrupt`` in the main thread,
so every path that Ctrl-C takes (torque off, runs marked KILLED, the resume line) runs for them too, and the
command exits with the shell's code for the signal (128 + its number: 130, 143, 129). Its temporary folders
are removed however it ends.

Python raises a signal handler's exception after whatever bytecode is running, and a library stopped halfway
can wedge the cleanup: SQLAlchemy interrupted inside a write holds the store's lock, so the runs cannot be
marked KILLED and the command hangs at exit. So a stop that lands inside such a library is raised as soon as
the main thread has left it (checked every 20 ms), and at the latest after 10 s. A second Ctrl-C stops at
once."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_received = signal.SIGINT  # what a KeyboardInterrupt stands for when no handler saw a signal
# libraries a KeyboardInterrupt must not cut through: the store's database layers (a write cut short keeps the
# database locked) and pybullet's client (cut short, it is collected half-built and prints a traceback)
FRAGILE_MODULES = ("sqlalchemy", "sqlite3", "alembic", "pybullet_utils")
RETRY_S = 0.02  # how often a deferred stop looks again whether the main thread has left the fragile code
LONGEST_DEFERRAL_S = 10.0  # a stop is raised after this long even inside fragile code: it must stop
EXIT_GRACE_S = 10.0  # a stopped command still running this long after its last line exits at once
_stopped_at: float | None = None  # when the first stop signal arrived
_pending = False  # a stop has arrived and waits for the main thread to leave fragile code


def stop_like_ctrl_c() -> None:
    """Install the handlers (in the main thread, before the command runs). A signal the command was started
    ignoring stays ignored: ``nohup`` ignores SIGHUP, a shell's background job SIGINT, on purpose."""
    for number in STOP_SIGNALS:
        if signal.getsignal(number) is not signal.SIG_IGN:
            signal.signal(number, _stop)


def _stop(number: int, frame) -> None:
    global _received, _stopped_at, _pending
    if _stopped_at is not None:  # a second Ctrl-C: the user insists
        _raise()
    _received = signal.Signals(number)
    _stopped_at, _pending = time.monotonic(), True
    # the cleanup the interrupt starts (turning the torque off, ending runs) must not be cut short by a
    # second SIGTERM or SIGHUP, as systemd and terminals send them; a second Ctrl-C still interrupts it
    for other in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(other, signal.SIG_IGN)
    signal.signal(signal.SIGALRM, lambda _number, later: _raise_when_safe(later))  # RETRY_S's look again
    _raise_when_safe(frame)


def _raise_when_safe(frame) -> None:
    """Raise the stop now, or look again in RETRY_S if the main thread is in fragile code."""
    if not _pending:  # raised already, by a second Ctrl-C
        return
    if _in_fragile_code(frame) and time.monotonic() - _stopped_at < LONGEST_DEFERRAL_S:
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    _raise()


def _raise() -> None:
    global _pending
    _pending = False
    signal.setitimer(signal.ITIMER_REAL, 0)
    raise KeyboardInterrupt(f"stopped by {_received.name}")


def _in_fragile_code(frame) -> bool:
    while frame is not None:
        module = frame.f_globals.get("__name__", "")
        if module.split(".")[0] in FRAGILE_MODULES:
            return True
        frame = frame.f_back
    return False


def stopped() -> bool:
    """Whether a stop signal has arrived."""
    return _stopped_at is not None


def exit_within_grace(code: int) -> None:
    """Exit with ``code`` at the latest ``EXIT_GRACE_S`` from now, as a stopped command ends. Its runs are
    ended and its folders removed by then, and Python's shutdown only joins the threads left; but a thread
    can wait forever for an import lock that the stop cut in the main thread (MLflow's threads import as they
    go), and the command would hang after its last line."""

    def exit_now() -> None:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)

    timer = threading.Timer(EXIT_GRACE_S, exit_now)
    timer.daemon = True  # the normal shutdown, when it ends in time, does not wait for it
    timer.start()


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


def work_folder() -> tempfile.TemporaryDirectory:
    """A temporary folder for a command's downloads and files, inside its scratch folder. A stop that lands
    mid-download leaves MLflow's download threads writing into it, so its removal can fail: the scratch
    folder's removal at exit takes what is left, and that failure must not take the stop's place."""
    return tempfile.TemporaryDirectory(ignore_cleanup_errors=True)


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
