"""MLflow, used as its users expect: the default store, nested runs, flat parameter names, our tags."""

from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import json
import logging
import os
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import mlflow
from mlflow.entities import RunStatus
from mlflow.store.db.db_types import DATABASE_ENGINES

from lever_flow import stopping, store

# MLflow looks for a Spark session each time it builds a client: an import of pyspark.sql that fails, after
# a search of sys.path, inside that module's import lock. A stop that cuts one leaves the lock held; MLflow's
# system-metrics thread, looking next, then waits for it forever, and ending the run waits for that thread
# (a deploy stopped as it began hung so). Where there is no pyspark, say so once: each such import then
# fails at once, taking no lock.
if importlib.util.find_spec("pyspark") is None:
    for _absent in ("pyspark", "pyspark.sql"):
        sys.modules.setdefault(_absent, None)

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"  # MLflow's own default store; artefacts under ./mlruns
SERVER_TIMEOUT_S = 5.0  # a tracking server that has not answered by then is not there
TAG_PREFIX = "lever_flow."
# metric names, one place (the workflow logs them, `lever-flow runs` reads them)
METRIC_DEMONSTRATE_SUCCESS = "demonstrate/success_rate"  # of the oracle's recorded episodes
METRIC_DEMONSTRATE_FINAL_ERROR = "demonstrate/final_error_mean"
METRIC_DEMONSTRATE_SECONDS = "demonstrate/seconds"  # wall time of recording them
METRIC_TRAIN_SUCCESS = "train/success_rate"
# with demonstrations, per epoch: the Q-filtered cloning loss, the share of demonstration rows cloned
METRIC_TRAIN_BC_LOSS = "train/bc_loss"
METRIC_TRAIN_BC_FILTER_RATE = "train/bc_filter_rate"
EVAL_PREFIX = "eval/"  # + a key of ``episodes.summary``: the held-out episodes after training
METRIC_EVAL_SUCCESS = EVAL_PREFIX + "success_rate"
METRIC_ZERO_SHOT_SUCCESS = EVAL_PREFIX + "zero_shot_success_rate"  # the same episodes before fine-tuning
TEST_PREFIX = "test/"  # + a key of ``episodes.summary``: the paper's five test episodes
METRIC_DEPLOY_SUCCESS = "deploy/success_rate"
METRIC_DEPLOY_FINAL_ERROR = "deploy/final_error_mean"
METRIC_DEPLOY_CONTROL_HZ = "deploy/control_hz"  # achieved control rate: 1 / mean step period
METRIC_DEPLOY_WORST_PERIOD = "deploy/worst_period"  # s: the longest step period
# `lever-flow measure`: the arm's state-read round trip (s), median and 90th percentile, and + "/<joint>" the
# scale of the model's servo gains that answers a step as the joint did
METRIC_ARM_LATENCY = "arm/latency"
METRIC_ARM_LATENCY_P90 = "arm/latency_p90"
METRIC_ARM_STIFFNESS = "arm/stiffness"
METRIC_EXPLAIN_ADDITIVITY = "explain/additivity_error"  # DeepExplainer: max |sum(SHAP) + E[f] - f(x)|
METRIC_EXPLAIN_AGREEMENT = "explain/rank_agreement"  # + "/<action>": Spearman, DeepExplainer vs second
# what `lever-flow runs` shows of each stage run, where the run has it
HEADLINE_METRICS = (
    METRIC_EVAL_SUCCESS,
    METRIC_ZERO_SHOT_SUCCESS,
    METRIC_TRAIN_SUCCESS,
    METRIC_DEMONSTRATE_SUCCESS,
    METRIC_DEPLOY_SUCCESS,
    METRIC_DEPLOY_CONTROL_HZ,
    METRIC_EXPLAIN_ADDITIVITY,
)


def tag(name: str) -> str:
    return TAG_PREFIX + name


ERROR_TAG = tag("error")  # why a run failed or was killed, in one line
OWNER_TAG = tag("pid")  # on every run lever-flow starts: the process that runs it (owners.py)
# a sweep's runs (``lever-flow sweep``)
SWEEP_TAG = tag("sweep")  # on the sweep run: what it sweeps
SWEEP_RUN_TAG = tag("sweep_run")  # on each workflow run of a sweep: the sweep run's id
VARIANT_TAG = tag("variant")  # ...its grid point, e.g. "finetune.agent.lr_actor=0.0008"
SEED_TAG = tag("seed")
VARIANT_KEY_TAG = tag("variant_key")  # hash of its resolved workflow and the code: what a rerun reuses
# on a train run, the version its policy became; on a deploy run, the version it ran: "<model>/<version>"
POLICY_VERSION_TAG = tag("policy_version")
MODEL_URI_TAG = tag("model_uri")  # on a deploy run outside any workflow: the policy model it deployed
TORCH_THREADS_TAG = tag("torch_threads")  # on each stage run that computes: the torch threads it ran with
NEAREST_PROFILE_TAG = tag("nearest_profile")  # on a measure run: the reality profiles nearest the arm
SOURCE_HASH_TAG = tag("source_hash")  # on workflow and stage runs: the content hash of the code (source.py)


FINISHED = RunStatus.to_string(RunStatus.FINISHED)
FAILED = RunStatus.to_string(RunStatus.FAILED)
KILLED = RunStatus.to_string(RunStatus.KILLED)


@contextmanager
def ending_runs(
    describe: Callable[[BaseException], str], end: Callable[[str, str | None], None] | None = None
) -> Iterator[None]:
    """Around the work of the runs this process opened: ``end(status, error)`` ends them FINISHED when the
    work returns, KILLED when it is stopped (Ctrl-C, SIGTERM: the error names the stop) and FAILED with
    ``describe(error)`` on any other error, which goes on. ``end`` defaults to ending the active runs."""
    end = end or end_active_runs
    try:
        yield
    except KeyboardInterrupt:
        end(KILLED, stopping.name())
        raise
    except BaseException as error:
        end(FAILED, describe(error))
        raise
    end(FINISHED, None)


def end_active_runs(status: str, error: str | None = None) -> None:
    """End every run this process has open (a stage run and its workflow run, say) with ``status`` and
    ``error``, the one line that says why, in ``ERROR_TAG``; where the database itself cannot be written
    (read-only, a full disk) there is nothing to record, and the error that led here is the one to tell."""
    while (run := mlflow.active_run()) is not None:
        try:
            if error is not None:
                mlflow.MlflowClient().set_tag(run.info.run_id, ERROR_TAG, error)
            mlflow.end_run(status=status)
        except mlflow.exceptions.MlflowException as failure:
            if database_failure(failure) is None:
                raise
            return


# what SQLite says when the database cannot be written, and what to do about it
DATABASE_FAILURES = {
    "readonly database": "it is read-only: make it and its folder writable, or use another store",
    "database or disk is full": "its disk is full: free space there, or use another store",
    "unable to open database file": "it cannot be opened: check its folder exists and is writable",
    "disk i/o error": "its disk failed a read or write: check the disk, or use another store",
}


def database_failure(error: BaseException) -> str | None:
    """One line for an error whose cause is the tracking database itself (read-only, a full disk), naming
    the database and what to do; None for any other error."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        text = str(error).lower()
        for said, advice in DATABASE_FAILURES.items():
            if said in text and (
                "sqlite" in text
                or "operationalerror" in type(error).__name__.lower()
                or "sqlite" in type(error).__module__
            ):
                uri = mlflow.get_tracking_uri()
                return f"the tracking database {store.database(uri) or uri} cannot be written: {advice}"
        error = error.__cause__ or error.__context__
    return None


class TrackingError(Exception):
    """The tracking store cannot be used: nothing answers at its URI."""


# s between samples of a stage run's system/* metrics: MLflow's default (10) logs nothing of a stage that
# ends sooner, as a short deploy does
SYSTEM_METRICS_INTERVAL_S = 1


def configure(tracking_uri: str | None = None, *, existing: bool = False, moved_ok: bool = False) -> str:
    """Point MLflow at ``tracking_uri``, else $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db; an http(s)
    URI must answer first, and with ``existing`` a SQLite store must be there (``TrackingError`` if not:
    commands that only read the store should not create one). A SQLite store that records its artefacts
    outside its folder (copied or moved) is refused, but ``moved_ok`` (to relocate it)."""
    uri = tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    check_uri(uri, "tracking URI" if tracking_uri else "$MLFLOW_TRACKING_URI")
    if existing and missing_sqlite_store(uri):
        relative = not Path(uri.removeprefix("sqlite:///")).is_absolute()
        where = f"{uri} in {Path.cwd()}" if relative else uri
        raise TrackingError(f"there is no MLflow store at {where}; `lever-flow run` creates one")
    if is_server(uri):
        check_server(uri)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # keep errors to one line
    mlflow.set_tracking_uri(uri)
    mlflow.set_system_metrics_sampling_interval(SYSTEM_METRICS_INTERVAL_S)
    # "Started monitoring system metrics." and two lines more per stage run: a command's output is its own
    logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)
    # a database error reaches the command as an exception, which it tells in one line: MLflow's own log
    # of it would print it again, as tracebacks (and its "Creating initial MLflow database tables...")
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    if uri.startswith("sqlite:///"):
        _open_sqlite_store(uri)
        if not moved_ok:
            try:
                command = "lever-flow relocate" + (f" --tracking-uri {uri}" if tracking_uri else "")
                store.check_in_place(store.database(uri), OWNER_TAG, command)
            except store.StoreMoved as error:
                raise TrackingError(str(error)) from None
    return uri


def _open_sqlite_store(uri: str) -> None:
    """Open (and, the first time, create) a SQLite store while holding a lock on its folder: two processes
    creating the same new store at once would both create its tables, and one fail ("table experiments
    already exists"). MLflow keeps the opened store for the process."""
    folder = Path(uri.removeprefix("sqlite:///")).resolve().parent
    folder.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(folder, os.O_RDONLY)
    try:  # quietly ("Creating initial MLflow database tables...": configure set that logger's level)
        fcntl.flock(descriptor, fcntl.LOCK_EX)
        mlflow.MlflowClient(uri).search_experiments(max_results=1)
    finally:
        os.close(descriptor)  # and with it the lock


def check_uri(uri: str, name: str = "tracking URI") -> None:
    """Refuse a URI that is neither a database store nor a server before MLflow does, in a traceback."""
    scheme = urlparse(uri).scheme.split("+")[0]  # postgresql+psycopg2: a database and its driver
    if scheme in ("", "file"):
        raise TrackingError(
            f"{name} {uri!r} is a path: MLflow's file store is deprecated and lever-flow does not use "
            f"it; use {DEFAULT_TRACKING_URI} or a server's http(s):// address"
        )
    if scheme not in (*DATABASE_ENGINES, "http", "https"):
        raise TrackingError(
            f"{name} {uri!r} is not an MLflow store or server: use {DEFAULT_TRACKING_URI}, another "
            f"database ({', '.join(e for e in DATABASE_ENGINES if e != 'sqlite')}) or a server's http(s):// "
            "address"
        )


def missing_sqlite_store(uri: str) -> bool:
    """A SQLite store that does not exist yet (MLflow would create it just to find nothing)."""
    prefix = "sqlite:///"
    return uri.startswith(prefix) and not Path(uri.removeprefix(prefix)).is_file()


def is_server(uri: str) -> bool:
    """Whether ``uri`` is a tracking server's address rather than a store this process opens itself."""
    return urlparse(uri).scheme in ("http", "https")


def check_server(uri: str, timeout: float = SERVER_TIMEOUT_S) -> None:
    """Fail at once when no MLflow server answers at ``uri`` (MLflow's client would retry for minutes) or
    what answers is not one. A server that asks for a login is left to MLflow, which has the credentials."""
    probe = uri.rstrip("/") + "/api/2.0/mlflow/experiments/search?max_results=1"
    try:
        urllib.request.urlopen(probe, timeout=timeout).close()
    except urllib.error.HTTPError as error:
        if error.code not in (401, 403):
            raise TrackingError(
                f"{uri} is not an MLflow tracking server (HTTP {error.code} from {probe})"
            ) from None
    except (urllib.error.URLError, OSError) as error:
        reason = getattr(error, "reason", error)
        raise TrackingError(f"no MLflow server answers at {uri} ({reason})") from None


# MLflow 3's UI opens an experiment on the page its kind says; without the tag it shows the GenAI
# onboarding ("Send your first trace") instead of the runs
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
EXPERIMENT_DESCRIPTION_TAG = "mlflow.note.content"  # what the UI shows as the experiment's description


# MLflow 3.18's UI picks its GenAI or model-training pages by a toggle of its own, not by the experiment's
# kind: a link that says which opens an experiment on its runs, and the toggle is remembered once clicked
UI_MODEL_TRAINING = "workflowType=machine_learning"


def ui_runs_links(ui_url: str) -> list[tuple[str, str]]:
    """(experiment name, the link to its runs in the MLflow UI at ``ui_url``) of each lever-flow experiment
    in the current store, those of model training (``EXPERIMENT_KIND``)."""
    ours = mlflow.search_experiments(filter_string=f"tags.`{EXPERIMENT_KIND_TAG}` = '{EXPERIMENT_KIND}'")
    base = ui_url.rstrip("/")
    return [(e.name, f"{base}/#/experiments/{e.experiment_id}/runs?{UI_MODEL_TRAINING}") for e in ours]


def experiment_id(name: str, description: str = "") -> str:
    """The experiment of a workflow, created on first use (a SQLite store's in ``mlruns/NAME`` beside it); two
    processes creating it at once both get it. Tagged as model training, with the workflow's
    ``description`` as its own, so that the UI opens it on its runs."""
    experiment = mlflow.get_experiment_by_name(name)
    if experiment is None:
        db = store.database(mlflow.get_tracking_uri())
        try:  # a SQLite store's artefacts beside it, wherever the command runs: a folder you can move
            mlflow.create_experiment(name, store.experiment_location(db, name) if db else None)
        except mlflow.exceptions.MlflowException as error:
            if error.error_code != "RESOURCE_ALREADY_EXISTS":  # else another process created it meanwhile
                raise
        experiment = mlflow.get_experiment_by_name(name)
    wanted = {EXPERIMENT_KIND_TAG: EXPERIMENT_KIND}
    if description:
        wanted[EXPERIMENT_DESCRIPTION_TAG] = description
    client = mlflow.MlflowClient()
    for key, value in wanted.items():
        if experiment.tags.get(key) != value:  # a new experiment, one made before, or by another tool
            client.set_experiment_tag(experiment.experiment_id, key, value)
    return experiment.experiment_id


def flatten(values: Any, prefix: str = "") -> dict[str, str]:
    """Nested parameters as MLflow params: ``pretrain.agent.lr_actor`` -> ``0.001``."""
    if isinstance(values, dict):
        out: dict[str, str] = {}
        for key, value in values.items():
            out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(values, (list, tuple)):
        return {prefix: json.dumps(list(values))}
    return {prefix: str(values)}


def code_version() -> str:
    """The git commit of the code that runs, with a hash of any uncommitted changes: provenance for the UI
    (what a cache key holds is ``source.source_hash``)."""
    root = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout

    try:
        commit, diff = git("rev-parse", "HEAD").strip(), git("diff", "HEAD")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}-dirty-{hashlib.sha256(diff.encode()).hexdigest()[:12]}" if diff else commit
