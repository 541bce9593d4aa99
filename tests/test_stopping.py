"""A stop signal never cuts a store write or pybullet's connection in two: it lands as soon as they end."""

import os
import subprocess
import sys

STORE_WRITE_STOPPED = """\
import os, signal, sys, time
import mlflow, sqlalchemy
from lever_flow import stopping

stopping.stop_like_ctrl_c()
mlflow.set_tracking_uri(sys.argv[1])
run = mlflow.start_run()

@sqlalchemy.event.listens_for(sqlalchemy.engine.Engine, "before_cursor_execute")
def stop_inside_the_write(conn, cursor, statement, *args):  # the signal lands mid-write, as it can
    if statement.startswith("INSERT INTO metrics"):
        os.kill(os.getpid(), signal.SIGTERM)

try:
    mlflow.log_metric("written", 1.0)
    print("write finished", flush=True)
    time.sleep(5)
    print("not stopped", flush=True)
except KeyboardInterrupt as stop:
    mlflow.end_run("KILLED")
    print(stop, flush=True)
"""


def run_script(script: str, *args: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    return subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=120, env=clean
    )


def test_a_stop_signal_inside_a_store_write_lands_after_it_and_the_run_is_marked_killed(tmp_path, new_store):
    from mlflow.tracking import MlflowClient

    store = f"sqlite:///{new_store(tmp_path)}"
    stopped = run_script(STORE_WRITE_STOPPED, store)
    assert stopped.stdout.splitlines() == ["write finished", "stopped by SIGTERM"], stopped.stderr[-2000:]
    (run,) = MlflowClient(store).search_runs(["0"])
    assert (run.info.status, run.data.metrics) == ("KILLED", {"written": 1.0})


def test_a_second_ctrl_c_stops_at_once_even_inside_a_store_write(tmp_path, new_store):
    twice = STORE_WRITE_STOPPED.replace(
        "os.kill(os.getpid(), signal.SIGTERM)",
        "os.kill(os.getpid(), signal.SIGINT); time.sleep(0.1); os.kill(os.getpid(), signal.SIGINT)",
    )
    stopped = run_script(twice, f"sqlite:///{new_store(tmp_path)}")
    assert stopped.stdout.splitlines() == ["stopped by SIGINT"], stopped.stderr[-2000:]


SIM_BUILD_STOPPED = """\
import os, signal, time
import pybullet
from lever_flow import stopping
from envs.pybullet_sim import PyBulletSim

connect = pybullet.connect
def stop_while_connecting(*args, **kwargs):  # the signal lands while pybullet's client is half-built
    os.kill(os.getpid(), signal.SIGTERM)
    return connect(*args, **kwargs)
pybullet.connect = stop_while_connecting

stopping.stop_like_ctrl_c()
try:
    sim = PyBulletSim()
    print("simulator built", flush=True)
    time.sleep(5)
except KeyboardInterrupt as stop:
    print(stop, flush=True)
"""


def test_a_stop_signal_while_pybullet_connects_lands_once_the_client_is_whole():
    stopped = run_script(SIM_BUILD_STOPPED)
    # it lands once the main thread has left pybullet's client: in the simulator's build or just after it
    assert stopped.stdout.splitlines()[-1] == "stopped by SIGTERM", stopped.stderr
    assert "Traceback" not in stopped.stderr and "Exception ignored" not in stopped.stderr


STUCK_AT_EXIT = """\
import os, signal, sys, threading
from lever_flow import stopping

stopping.stop_like_ctrl_c()
stopping.EXIT_GRACE_S = 1.0
held = threading.Lock()
held.acquire()  # as an import lock a stop cut in the main thread stays held
threading.Thread(target=held.acquire).start()  # a thread that waits for it: Python's shutdown joins it
try:
    os.kill(os.getpid(), signal.SIGTERM)
    threading.Event().wait(5)
except KeyboardInterrupt as stop:
    print(stop, flush=True)
    stopping.exit_within_grace(stopping.exit_code())
    sys.exit(stopping.exit_code())
"""


def test_a_stopped_command_whose_threads_wait_forever_still_exits_with_the_stop_s_code():
    ended = run_script(STUCK_AT_EXIT)
    assert ended.returncode == 143 and ended.stdout.splitlines() == ["stopped by SIGTERM"], ended.stderr
