"""Helpers the tests share: the CLI and its store, the tiny workflow files, HER's coded episodes. Test
modules import from here, never from each other.

The CLI runs in this process (``lever_flow``) unless a process of its own is what a test is about: a signal
that stops it, a server it starts, an install, a limit on its process, or what reaches a real terminal from
the imports and from C (``lever_flow_process``); each such test says why where it is not plain."""

import contextlib
import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

import torch
from mlflow.tracking import MlflowClient
from tensordict import TensorDict
from tiny import DEPLOY_STAGE, PRETRAIN_STAGE

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "workflows" / "smoke.yaml"
BIN = Path(sys.executable).parent


def clean_env() -> dict[str, str]:
    """This process's environment without MLflow's variables: the CLI then uses the store in its cwd."""
    return {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}


def lever_flow_process(
    cwd: Path | str | None, *args, timeout: float = 600, env: dict[str, str] | None = None
):
    """``lever-flow ARGS``, the console script, in a process of its own in ``cwd``, on the default store
    there (``env``: variables to add)."""
    return subprocess.run(
        [str(BIN / "lever-flow"), *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=clean_env() | (env or {}),
    )


class CommandTimedOut(BaseException):
    """A command run in this process outlasted its timeout (not an ``Exception``: no handler of the
    command's own takes it for one of its errors)."""


def lever_flow(cwd: Path | str | None, *args, timeout: float = 600, env: dict[str, str | None] | None = None):
    """``lever-flow ARGS`` in this process as the console script runs it (Typer's runner), in ``cwd`` (None:
    here) on the default store there: a ``subprocess.CompletedProcess``, with an uncaught error's traceback
    on its stderr as Python prints it. As in a process of its own: none of this process's MLflow variables
    (``env``: variables to set, or with None to unset), its temporary folders in one scratch folder, the
    logs of libraries on its stdout and stderr; and after it, this process as it was (its cwd, environment,
    torch threads, MLflow tracking URI, signal handlers; no store of that folder kept open). Not as in a
    process of its own: no stop-signal handlers (the tests that stop a command run it in one), and what
    imports print, Python's warnings (pytest records them) and what C code writes to the file descriptors
    do not reach its output. A run it leaves active fails the test; after ``timeout`` s it is ended by
    ``CommandTimedOut``."""
    import mlflow
    from mlflow.tracking._tracking_service import utils as tracking_utils
    from typer.testing import CliRunner

    from lever_flow import stopping
    from lever_flow.cli import app

    args = [str(arg) for arg in args]
    active = mlflow.active_run()  # a command of its own process starts with none
    assert active is None, f"MLflow run {active.info.run_id} is active before lever-flow {' '.join(args)}"
    before = {
        "environ": dict(os.environ),
        "cwd": os.getcwd(),
        "tempdir": tempfile.tempdir,
        "uri": tracking_utils._tracking_uri,
        "threads": torch.get_num_threads(),
        "handlers": {number: signal.getsignal(number) for number in stopping.STOP_SIGNALS},
    }
    for name in [name for name in os.environ if name.startswith("MLFLOW_")]:
        del os.environ[name]
    for name, value in (env or {}).items():  # before the scratch folder is made: $TMPDIR places it
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
    tempfile.tempdir = None  # as in a new process: from $TMPDIR
    forget_relative_stores()

    def too_long(number, frame):
        raise CommandTimedOut(f"lever-flow {' '.join(args)} did not end within {timeout} s")

    alarm = signal.signal(signal.SIGALRM, too_long)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        if cwd is not None:
            os.chdir(cwd)
        with stopping.scratch_directory(), library_logs_to_the_command():
            result = CliRunner().invoke(app, args, prog_name="lever-flow")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, alarm)
        for number, handler in before["handlers"].items():  # `emulate` sets its own for SIGTERM
            signal.signal(number, handler)
        left = mlflow.active_run()
        while mlflow.active_run() is not None:  # not into the next test's runs
            mlflow.end_run("FAILED")
        os.chdir(before["cwd"])
        tempfile.tempdir = before["tempdir"]
        torch.set_num_threads(before["threads"])
        mlflow.set_tracking_uri(before["uri"])
        forget_relative_stores()
        os.environ.clear()
        os.environ.update(before["environ"])
    assert left is None, f"lever-flow {' '.join(args)} left its MLflow run {left.info.run_id} active"
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        stderr += "".join(traceback.format_exception(*result.exc_info))
    return subprocess.CompletedProcess(["lever-flow", *args], result.exit_code, result.stdout, stderr)


class _Current:
    """A stream that is whatever ``sys.stdout`` or ``sys.stderr`` is at each write: what a library's log
    handler holds when a terminal is the process's only one."""

    def __init__(self, name: str):
        self.name = name

    def write(self, text: str) -> int:
        return getattr(sys, self.name).write(text)

    def flush(self) -> None:
        getattr(sys, self.name).flush()


@contextlib.contextmanager
def library_logs_to_the_command():
    """The log handlers libraries made on this process's stdout or stderr (torchrl's, tensordict's) write
    to the command's, and a record nothing handles to its stderr, as Python's last resort would (pytest
    handles those of the root logger itself)."""
    streams = {id(sys.stdout): "stdout", id(sys.__stdout__): "stdout"}
    streams |= {id(sys.stderr): "stderr", id(sys.__stderr__): "stderr"}
    loggers = [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]
    swapped = []
    for logger in loggers:
        for handler in getattr(logger, "handlers", []):
            name = streams.get(id(getattr(handler, "stream", None)))
            if isinstance(handler, logging.StreamHandler) and name is not None:
                swapped.append((handler, handler.setStream(_Current(name))))
    root, last_resort = logging.getLogger(), None
    if all(type(handler).__module__.startswith("_pytest") for handler in root.handlers):
        last_resort = logging.StreamHandler(_Current("stderr"))
        last_resort.setLevel(logging.WARNING)
        root.addHandler(last_resort)
    try:
        yield
    finally:
        if last_resort is not None:
            root.removeHandler(last_resort)
        for handler, stream in swapped:
            handler.setStream(stream)


def forget_relative_stores() -> None:
    """Close the stores this process opened at a relative URI (the CLI's default, sqlite:///mlflow.db).
    MLflow keeps each store it opens for the process, by URI: the one of the first folder a command ran in
    would be every later folder's."""
    from mlflow.store.model_registry.sqlalchemy_store import SqlAlchemyStore as RegistryStore
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore
    from mlflow.tracking._model_registry.registry import ModelRegistryStoreRegistry
    from mlflow.tracking._tracking_service.registry import TrackingStoreRegistry

    forgotten = False
    for kind in (SqlAlchemyStore, RegistryStore):
        for uri in list(kind._engine_map):
            if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_absolute():
                kind._engine_map.pop(uri).dispose()
                forgotten = True
    if forgotten:  # the stores built on them: the others are built again on their open databases
        TrackingStoreRegistry._get_store_with_resolved_uri.cache_clear()
        ModelRegistryStoreRegistry._get_store_with_resolved_uri.cache_clear()


def migrated_store(folder: Path) -> Path:
    """A SQLite store made in ``folder`` as a command makes one (MLflow's migrations: seconds), less the
    Default experiment MLflow adds to every new store: that one records the absolute path of the folder it
    was made in, and the first command to open a copy adds it again with the copy's own, as it does in a
    new store. Copy it with ``copy_store``."""
    db = folder / "mlflow.db"
    MlflowClient(f"sqlite:///{db}").search_experiments(max_results=1)
    with contextlib.closing(sqlite3.connect(db)) as connection, connection:
        connection.execute("DELETE FROM experiments WHERE experiment_id = 0")
    return db


def copy_store(template: Path, folder: Path) -> Path:
    """A copy of the store ``template`` (``migrated_store``) as ``folder``/mlflow.db, the default store of
    a command run there: a new store in a tenth of a second. Only where a test's folder has none yet."""
    db = Path(folder) / "mlflow.db"
    assert not db.exists(), f"{db} is there already"
    shutil.copyfile(template, db)
    return db


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{cwd / 'mlflow.db'}")


def runs_of(cwd: Path):
    c = client(cwd)
    return [run for e in c.search_experiments() for run in c.search_runs([e.experiment_id])]


def assert_refused(tmp_path, content, overrides, message, command) -> None:
    """``lever-flow COMMAND FILE -S ...`` on a workflow file holding ``content``, in ``tmp_path`` (its
    default store): refused in one line holding ``message``, exit 2, nothing on stdout."""
    workflow = tmp_path / "bad.yaml"
    workflow.write_text(content)
    args = [command[0], str(workflow), *command[1:]]
    for override in overrides:
        args += ["-S", override]
    result = lever_flow(tmp_path, *args)
    assert result.returncode == 2, result.stderr  # an uncaught error would be exit 1, with its traceback
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and result.stdout == "", result.stdout + result.stderr


PRETRAIN = "name: tiny\nstages:\n" + PRETRAIN_STAGE
# ...then one short episode on the emulator (or on a serial port that is not there)
TINY = PRETRAIN + DEPLOY_STAGE + "      hardware: {dynamixel_port: /dev/ttyNOTHERE}\n"


def tiny(cwd, text: str = TINY):
    path = cwd / "tiny.yaml"
    path.write_text(text)
    return str(path)


T = 10


def coded_episodes(first_id: int, count: int) -> TensorDict:
    """Episodes whose entries say where they come from: observation = (episode, t); the achieved goal of
    state t is episode * 1000 + t, so a goal tells its episode and time; real goals are -1."""
    episode = torch.arange(first_id, first_id + count, dtype=torch.float32).view(-1, 1, 1).expand(count, T, 1)
    time = torch.arange(T, dtype=torch.float32).view(1, -1, 1).expand(count, T, 1)
    return TensorDict(
        {
            "observation": torch.cat([episode, time], -1),
            "achieved_goal": episode * 1000 + time,
            "desired_goal": -torch.ones(count, T, 1),
            "action": torch.zeros(count, T, 2),
            "next": {
                "observation": torch.cat([episode, time + 1], -1),
                "achieved_goal": episode * 1000 + time + 1,
                "desired_goal": -torch.ones(count, T, 1),
                "reward": torch.full((count, T, 1), 7.0),
                "done": (time == T - 1).bool(),
                "terminated": torch.zeros(count, T, 1, dtype=torch.bool),
            },
        },
        batch_size=[count, T],
    )


def exact_match(achieved, desired):
    return -(achieved != desired).float()
