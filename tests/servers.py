"""Servers tests start on loopback: a free port, and waiting until one answers."""

from __future__ import annotations

import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_healthy(
    url: str, process: subprocess.Popen, timeout: float = 120, log: Path | None = None
) -> None:
    """Poll ``url``/health until it answers 200; fail if ``process`` exits or ``timeout`` s pass, showing
    the end of the server's ``log`` where it has one."""

    def fail(why: str) -> None:
        tail = "" if log is None else "; its log ends:\n" + "\n".join(log.read_text().splitlines()[-5:])
        pytest.fail(why + tail)

    deadline = time.time() + timeout
    while time.time() < deadline:
        if process.poll() is not None:
            fail(f"the server exited with code {process.returncode} before it answered")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    fail(f"{url} did not answer within {timeout:.0f} s")
