"""The smoke workflow against a real ``mlflow server`` on loopback, over HTTP, artefacts proxied by it: a
team's set-up, so its pretrain stage collects in two worker processes.

The server's backend store is a SQLite file, or ``$LEVER_FLOW_TEST_BACKEND_STORE_URI`` when set:
``scripts/check_postgres_server.py`` runs this file against a throwaway PostgreSQL that way.
"""

import contextlib
import os
import re
import signal
import subprocess
from pathlib import Path
from urllib.parse import urlparse

import pytest
from helpers import BIN, SMOKE, lever_flow, lever_flow_process
from mlflow.tracking import MlflowClient
from servers import free_port, wait_until_healthy

BACKEND_STORE_ENV = "LEVER_FLOW_TEST_BACKEND_STORE_URI"


@pytest.fixture(scope="module")
def server(tmp_path_factory, new_store):
    """A real ``mlflow server`` (one worker) serving artefacts from its own directory; stopped after."""
    root = tmp_path_factory.mktemp("server")
    url, artifacts = f"http://127.0.0.1:{free_port()}", root / "artifacts"
    backend = os.environ.get(BACKEND_STORE_ENV)
    if not backend:
        backend = f"sqlite:///{new_store(root)}"  # migrated once a session: the server starts on it
    log_path = root / "server.log"
    log = log_path.open("w")
    process = subprocess.Popen(
        [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", url.rsplit(":", 1)[1]]
        + ["--backend-store-uri", backend, "--artifacts-destination", str(artifacts), "--workers", "1"],
        cwd=root,
        stdout=log,
        stderr=subprocess.STDOUT,
        # without MLflow's job runner (GenAI jobs; lever-flow starts none), a process of its own that
        # imports MLflow beside the server's and doubles its start
        env=os.environ | {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
        start_new_session=True,  # its own process group: the server and its uvicorn worker stop together
    )
    try:
        wait_until_healthy(url, process, log=log_path)
        yield url, artifacts
    finally:
        with contextlib.suppress(ProcessLookupError):  # it may have exited on its own
            os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=30)
        log.close()


@pytest.fixture(scope="module")
def smoke_on_server(server, tmp_path_factory):
    """One smoke workflow run through the CLI against the server; returns its run id and the client."""
    url, artifacts = server
    cwd = tmp_path_factory.mktemp("client")
    workers = "pretrain.collector={workers: 2, backend: multiprocess}"
    # in a process of its own: its collector starts worker processes from it, setting its start method
    result = lever_flow_process(cwd, "run", str(SMOKE), "-S", workers, "--tracking-uri", url)
    assert result.returncode == 0, result.stderr[-2000:]
    run_id = result.stdout.strip().splitlines()[-1].split()[-1]
    c = MlflowClient(tracking_uri=url)
    stages = {
        r.data.tags["lever_flow.stage"]: r
        for r in c.search_runs(
            [c.get_run(run_id).info.experiment_id], f"tags.`mlflow.parentRunId` = '{run_id}'"
        )
    }
    return c, run_id, stages, cwd, artifacts


def test_the_runs_finish_on_the_server_with_their_metrics(smoke_on_server):
    c, run_id, stages, _, _ = smoke_on_server
    assert c.get_run(run_id).info.status == "FINISHED"
    assert set(stages) == {"pretrain", "finetune", "deploy", "explain"}
    assert {r.info.status for r in stages.values()} == {"FINISHED"}
    for stage, metric in [
        ("pretrain", "eval/success_rate"),
        ("finetune", "eval/zero_shot_success_rate"),
        ("deploy", "deploy/control_hz"),
        ("explain", "explain/additivity_error"),
    ]:
        assert metric in stages[stage].data.metrics, (stage, metric)
    assert [m.step for m in c.get_metric_history(stages["pretrain"].info.run_id, "train/success_rate")] == [1]
    params = stages["pretrain"].data.params
    assert (params["pretrain.collector.backend"], params["pretrain.collector.workers"]) == (
        "multiprocess",
        "2",
    )


def test_artefacts_are_uploaded_through_the_server_into_its_directory(smoke_on_server, tmp_path):
    c, run_id, stages, cwd, artifacts = smoke_on_server

    def on_server(run_id: str, path: str) -> Path:
        uri = urlparse(c.get_run(run_id).info.artifact_uri)
        assert uri.scheme == "mlflow-artifacts"  # the client talks HTTP to the server, not to a path
        return artifacts / uri.path.lstrip("/") / path

    checkpoint = on_server(stages["finetune"].info.run_id, "checkpoint/agent.pt")
    assert checkpoint.is_file()
    downloaded = c.download_artifacts(stages["finetune"].info.run_id, "checkpoint/agent.pt", str(tmp_path))
    assert Path(downloaded).read_bytes() == checkpoint.read_bytes()
    assert on_server(run_id, "workflow.yaml").is_file()
    assert on_server(stages["deploy"].info.run_id, "episodes/episode_1.npz").is_file()
    assert on_server(stages["explain"].info.run_id, "explain/attributions.rrd").is_file()
    assert len(list(artifacts.glob("*/models/*/artifacts/MLmodel"))) == 2  # both train stages' policies
    assert not list(cwd.iterdir())  # no ./mlruns, no ./mlflow.db where the client ran


def test_lineage_tags_link_each_stage_to_the_runs_it_used(smoke_on_server):
    _, _, stages, _, _ = smoke_on_server
    ids = {name: run.info.run_id for name, run in stages.items()}
    tags = {name: run.data.tags for name, run in stages.items()}
    assert tags["finetune"]["lever_flow.init_from"] == ids["pretrain"]
    assert tags["finetune"]["lever_flow.upstream.pretrain"] == ids["pretrain"]
    assert tags["deploy"]["lever_flow.policy_from"] == ids["finetune"]
    assert tags["explain"]["lever_flow.upstream.deploy"] == ids["deploy"]
    assert all(t["mlflow.source.git.commit"] for t in tags.values())


def test_ui_on_a_server_points_at_the_servers_own_ui(server, tmp_path):
    url, _ = server
    result = lever_flow(tmp_path, "ui", "--tracking-uri", url, timeout=60)
    assert result.returncode == 0, result.stderr  # not `mlflow ui` on an http store, which cannot serve one
    said, *links = result.stdout.strip().splitlines()
    assert said == f"{url} is an MLflow server, which serves its own UI: open {url} in a browser"
    runs_page = rf"  \S+: {re.escape(url)}/#/experiments/\d+/runs\?workflowType=machine_learning"
    assert all(re.fullmatch(runs_page, line) for line in links), links  # on the UI's model-training pages
