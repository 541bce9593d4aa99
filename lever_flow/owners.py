"""Which process runs an MLflow run, and ending the runs whose process died without ending them.

Every run lever-flow starts carries the host, the PID and the start time of the process that runs it. A
``kill -9`` (or a power cut) cannot be caught, so its runs stay RUNNING; ``end_orphans`` finds those whose
process is gone from this host and marks them KILLED. A PID can be reused: with the process's start time
(Linux's /proc) a new process with the same PID is not mistaken for the old one.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import mlflow
from mlflow.entities import Run, RunStatus

from lever_flow.tracking import ERROR_TAG, OWNER_TAG, is_server, tag

HOST_TAG, PID_TAG, STARTED_TAG = tag("host"), OWNER_TAG, tag("process_start")
ORPHAN_ERROR = "its process ended without ending the run (killed, or the machine stopped)"


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` in clock ticks since boot; '' if there is no such process, None
    where /proc cannot tell (not Linux)."""
    if not Path("/proc/self/stat").exists():
        return None
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def owner_tags() -> dict[str, str]:
    """The tags that say this process runs a run."""
    pid = os.getpid()
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(pid), STARTED_TAG: _process_start(pid) or ""}


def owner(run: Run) -> str:
    """ "pid P on host H", as a message names the process of ``run``."""
    tags = run.data.tags
    return f"pid {tags.get(PID_TAG, '?')} on host {tags.get(HOST_TAG, '?')}"


def owner_alive(run: Run) -> bool | None:
    """Whether the process that runs ``run`` still lives; None when it ran on another host (or before runs
    carried their process), which this one cannot see."""
    tags = run.data.tags
    if tags.get(HOST_TAG) != socket.gethostname() or not tags.get(PID_TAG, "").isdigit():
        return None
    pid = int(tags[PID_TAG])
    started = _process_start(pid)
    if started is None:  # no /proc: a signal 0 says whether the PID is taken
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return started != "" and started == tags.get(STARTED_TAG, started)


def end_orphans(experiment_ids: list[str]) -> list[str]:
    """Mark KILLED the RUNNING lever-flow runs of these experiments whose process is gone from this host;
    returns their ids."""
    if not experiment_ids:
        return []
    running = mlflow.search_runs(
        experiment_ids,
        filter_string=f"attributes.status = 'RUNNING' and tags.`{PID_TAG}` != ''",
        output_format="list",
    )
    client = mlflow.MlflowClient()
    ended = []
    for run in running:
        if owner_alive(run) is False:
            client.set_tag(run.info.run_id, ERROR_TAG, f"{ORPHAN_ERROR} ({owner(run)})")
            client.set_terminated(run.info.run_id, RunStatus.to_string(RunStatus.KILLED))
            ended.append(run.info.run_id)
    return ended


def claim(run_id: str) -> bool:
    """Mark the run ``run_id`` RUNNING by this process unless it is RUNNING already; False if it was. In a
    database store the test and the claim are one transaction, so of two commands resuming the same run at
    once one wins. A tracking server's API has no such transaction: there the caller's status check is all
    (two resumes in the same second can both go ahead)."""
    uri = mlflow.get_tracking_uri()
    if is_server(uri):
        return True
    import sqlalchemy

    engine = sqlalchemy.create_engine(uri, connect_args={"timeout": 30} if uri.startswith("sqlite") else {})
    try:
        with engine.begin() as connection:  # one transaction: committed whole, or rolled back
            claimed = connection.execute(
                sqlalchemy.text(
                    "UPDATE runs SET status = 'RUNNING', end_time = NULL "
                    "WHERE run_uuid = :run AND status != 'RUNNING'"
                ),
                {"run": run_id},
            ).rowcount
            if not claimed:
                return False
            tags = owner_tags()
            connection.execute(
                sqlalchemy.text("DELETE FROM tags WHERE run_uuid = :run AND key IN :keys").bindparams(
                    sqlalchemy.bindparam("keys", expanding=True)
                ),
                {"run": run_id, "keys": list(tags)},
            )
            connection.execute(
                sqlalchemy.text("INSERT INTO tags (key, value, run_uuid) VALUES (:key, :value, :run)"),
                [{"key": key, "value": value, "run": run_id} for key, value in tags.items()],
            )
    finally:
        engine.dispose()
    return True
