"""The team set-up, checked end to end on this machine: a throwaway PostgreSQL cluster on loopback as the
backend store of a real ``mlflow server``, the smoke workflow run against it over HTTP
(``tests/test_tracking_server.py``, the same checks the suite runs on SQLite), then the runs read back
from PostgreSQL itself. Everything is removed afterwards; the exit code is non-zero on any failure.

    .venv/bin/python scripts/check_postgres_server.py

Needs PostgreSQL's ``initdb`` and ``pg_ctl`` on PATH and ``pip install -e '.[team]'`` (psycopg2).
PostgreSQL refuses to run as root: run as root, the cluster runs as ``nobody``.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import psycopg2

ROOT = Path(__file__).resolve().parent.parent
TEST = "tests/test_tracking_server.py"
BACKEND_STORE_ENV = "LEVER_FLOW_TEST_BACKEND_STORE_URI"  # what the test's server fixture reads
DATABASE = "mlflow"


def say(line: str) -> None:
    print(f"check_postgres_server: {line}", flush=True)


def as_postgres_user(user: str | None, *command: str) -> None:
    """Run a PostgreSQL tool, as ``user`` when we are root; its output only when it fails."""
    done = subprocess.run(
        [*(["runuser", "-u", user, "--"] if user else []), *command], capture_output=True, text=True
    )
    if done.returncode != 0:
        raise RuntimeError(f"{command[0]} failed ({done.returncode}): {(done.stderr or done.stdout).strip()}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def runs_by_status(port: int) -> dict[str, int]:
    """MLflow's ``runs`` table, read with PostgreSQL's own client library."""
    with psycopg2.connect(host="127.0.0.1", port=port, user="postgres", dbname=DATABASE) as connection:
        with connection.cursor() as cursor:
            cursor.execute("SELECT status, count(*) FROM runs GROUP BY status")
            return dict(cursor.fetchall())


def main() -> int:
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if not (initdb and pg_ctl):
        say("error: PostgreSQL's initdb and pg_ctl are not on PATH")
        return 2
    user = "nobody" if os.geteuid() == 0 else None
    workdir = Path(tempfile.mkdtemp(prefix="lever-flow-postgres-"))
    data, port = workdir / "data", free_port()
    started = False
    try:
        if user:
            entry = pwd.getpwnam(user)
            os.chown(workdir, entry.pw_uid, entry.pw_gid)
        as_postgres_user(user, initdb, "-D", str(data), "-U", "postgres", "--auth=trust", "--no-sync")
        options = f"-p {port} -k {workdir} -c listen_addresses=127.0.0.1"
        started = True  # from here on, stop it whatever happens
        as_postgres_user(
            user, pg_ctl, "-D", str(data), "-l", str(workdir / "postgres.log"), "-o", options, "-w", "start"
        )
        connection = psycopg2.connect(host="127.0.0.1", port=port, user="postgres", dbname="postgres")
        connection.autocommit = True  # CREATE DATABASE cannot run inside a transaction
        with connection.cursor() as cursor:
            cursor.execute("SHOW server_version")
            say(f"PostgreSQL {cursor.fetchone()[0]} on 127.0.0.1:{port} (cluster in {data})")
            cursor.execute(f"CREATE DATABASE {DATABASE}")
        connection.close()
        # SQLAlchemy 2.1 reads a bare postgresql:// as psycopg 3; the team extra installs psycopg2
        uri = f"postgresql+psycopg2://postgres@127.0.0.1:{port}/{DATABASE}"
        say(f"{TEST}: mlflow server --backend-store-uri {uri}, the smoke workflow over HTTP")
        tests = subprocess.run(
            [sys.executable, "-m", "pytest", TEST, "-vv", "-p", "no:cacheprovider", "-p", "no:warnings"],
            cwd=ROOT,
            env={**os.environ, BACKEND_STORE_ENV: uri},
        )
        if tests.returncode != 0:
            say(f"FAILED: {TEST} exited with {tests.returncode}")
            return 1
        runs = runs_by_status(port)
        say(f"runs in PostgreSQL by status: {runs}")
        if runs != {"FINISHED": 5}:  # the workflow run and its four stages, nothing else
            say("FAILED: expected the workflow run and its four stage runs, all FINISHED")
            return 1
        say("OK: an MLflow server on PostgreSQL tracks the smoke workflow end to end")
        return 0
    except (RuntimeError, psycopg2.Error) as error:
        say(f"FAILED: {error}".strip())
        return 1
    finally:
        if started:
            try:
                as_postgres_user(user, pg_ctl, "-D", str(data), "-m", "fast", "-w", "stop")
            except RuntimeError as error:  # e.g. it never came up
                say(f"note: {error}")
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
