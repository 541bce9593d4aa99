"""Sweeps end to end: the CLI on a tiny two-stage workflow, serially (in this process) and on a real local
Ray (in a process of its own), checked in the MLflow store; the grid's parsing in-process."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from helpers import PRETRAIN, client, lever_flow, lever_flow_process, runs_of, tiny

from lever_flow.sweep import NO_GRID, Variant, expand, parse_grid, split_values, sweep_overrides
from lever_flow.workflow.errors import WorkflowError
from lever_flow.workflow.loader import load_workflow

# pretrain in a few seconds
GRID = ("--seeds", "2", "-S", "deploy.emulate=true,false")


def error_lines(result) -> list[str]:
    """What a run said on stderr besides its progress bars and MLflow's and Ray's log lines."""
    return [line for line in result.stderr.splitlines() if line.startswith(("error", "Traceback"))]


def sweep_runs(cwd, sweep_id: str) -> list:
    return [r for r in runs_of(cwd) if r.data.tags.get("lever_flow.sweep_run") == sweep_id]


def sweep_id_of(result) -> str:
    return next(line.split()[-1] for line in result.stdout.splitlines()[::-1] if line.startswith("sweep run"))


def test_values_split_at_top_level_commas_only():
    assert split_values("1e-3,5e-4") == ["1e-3", "5e-4"]
    assert split_values("[0.2, 0.05],[0.22,0]") == ["[0.2, 0.05]", "[0.22,0]"]
    assert split_values("{a: 1, b: 2}, 'x,y'") == ["{a: 1, b: 2}", "'x,y'"]
    assert split_values("3") == ["3"]


def test_each_seed_of_a_sweep_seeds_the_demonstrations_the_training_and_the_second_estimator():
    overrides = sweep_overrides(load_workflow("workflows/demos.yaml"), 3, None)
    assert overrides == {
        "demonstrate.seed": "3",
        "pretrain.agent.seed": "3",
        "finetune.agent.seed": "3",
        "explain.second_estimator.seed": "3",
    }


def test_the_grid_is_every_combination_times_the_seeds():
    grid = parse_grid(["a.x=1,2", "b.y=fast", "c.z=[1,2],[3]"])
    assert grid == [("a.x", ["1", "2"]), ("b.y", ["fast"]), ("c.z", ["[1,2]", "[3]"])]
    variants = expand(grid, seeds=2)
    assert len(variants) == 8 and [v.seed for v in variants[:2]] == [0, 1]
    assert variants[0] == Variant(("a.x=1", "b.y=fast", "c.z=[1,2]"), "a.x=1 c.z=[1,2]", 0)
    assert {v.label for v in variants} == {
        "a.x=1 c.z=[1,2]",
        "a.x=1 c.z=[3]",
        "a.x=2 c.z=[1,2]",
        "a.x=2 c.z=[3]",
    }
    assert [v.label for v in expand([], seeds=3)] == [NO_GRID] * 3


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["a.x"], "expected STAGE.key.path=value"),
        (["a.x=1,,2"], "an empty value in the list"),
        (["a.x=1,1"], "a value is listed twice"),
        (["a.x=1", "a.x=2"], "given twice"),
    ],
)
def test_a_bad_grid_is_refused(sets, message):
    with pytest.raises(WorkflowError, match=message):
        parse_grid(sets)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("-S", "pretrain.agent.seed=1,2"), "-S pretrain.agent.seed: the sweep sets it"),
        (("-S", "ghost.x=1,2"), "'ghost' is not a stage"),
        (
            ("-S", "pretrain.agent.lr_actor=0.001,fast"),
            "pretrain.params.agent.lr_actor: Input should be a valid number",
        ),
        (("-S", "deploy.emulate"), "expected STAGE.key.path=value"),
        (("--ray-address", "127.0.0.1:6379"), "--ray-address needs --executor ray"),
        (("--executor", "ray", "--ray-address", "127.0.0.1:1"), "--ray-address 127.0.0.1:1: no Ray there"),
    ],
)
def test_bad_sweep_input_is_one_line_exit_2_and_no_run(tmp_path, args, message):
    result = lever_flow(tmp_path, "sweep", tiny(tmp_path), *args)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stdout + result.stderr
    assert not (tmp_path / "mlflow.db").exists()


@pytest.fixture(scope="module")
def swept(tmp_path_factory, new_store):
    """Two grid points x two seeds, serially: the emulated deploys finish, those on no hardware fail."""
    cwd = tmp_path_factory.mktemp("sweep")
    new_store(cwd)
    result = lever_flow(cwd, "sweep", tiny(cwd), *GRID)
    return cwd, sweep_id_of(result), result


def test_a_sweep_groups_its_runs_under_one_sweep_run(swept):
    cwd, sweep_id, result = swept
    sweep = client(cwd).get_run(sweep_id)
    assert sweep.data.tags["lever_flow.sweep"] == "2 seeds; deploy.emulate=true,false"
    assert sweep.data.params == {"seeds": "2", "executor": "local", "cpus_per_run": "None"}
    runs = sweep_runs(cwd, sweep_id)
    assert sorted((r.data.tags["lever_flow.variant"], r.data.tags["lever_flow.seed"]) for r in runs) == [
        ("deploy.emulate=false", "0"),
        ("deploy.emulate=false", "1"),
        ("deploy.emulate=true", "0"),
        ("deploy.emulate=true", "1"),
    ]
    assert all(r.data.tags["mlflow.parentRunId"] == sweep_id for r in runs)  # nested in the MLflow UI
    seeds = {
        r.data.params["pretrain.agent.seed"] for r in runs_of(cwd) if "pretrain.agent.seed" in r.data.params
    }
    assert seeds == {"0", "1"}
    # a grid point differing only downstream reuses the upstream stage of the same seed
    assert result.stdout.count("pretrain: running") == 2 and result.stdout.count("pretrain: cached") == 2
    listing = lever_flow(cwd, "runs")
    assert f"sweep {sweep_id[:8]}: deploy.emulate=false seed 1" in listing.stdout
    assert "    error: deploy: servo bus (U2D2): no serial port /dev/ttyNOTHERE" in listing.stdout


def test_a_failing_variant_is_failed_with_its_error_while_the_others_finish(swept):
    cwd, sweep_id, result = swept
    assert result.returncode == 1 and "Traceback" not in result.stderr
    lines = error_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: 2 of 4 runs failed: deploy.emulate=false seed 0: deploy: servo bus")
    status = {
        (r.data.tags["lever_flow.variant"], r.data.tags["lever_flow.seed"]): r
        for r in sweep_runs(cwd, sweep_id)
    }
    for seed in "01":
        assert status["deploy.emulate=true", seed].info.status == "FINISHED"
        failed = status["deploy.emulate=false", seed]
        assert failed.info.status == "FAILED"
        assert "no serial port /dev/ttyNOTHERE" in failed.data.tags["lever_flow.error"]
    assert client(cwd).get_run(sweep_id).info.status == "FAILED"
    assert "RUNNING" not in {r.info.status for r in runs_of(cwd)}


def test_the_summary_is_mean_and_std_of_the_runs_metrics(swept, tmp_path):
    import numpy as np

    cwd, sweep_id, result = swept
    c = client(cwd)
    summary = json.loads(open(c.download_artifacts(sweep_id, "sweep/summary.json", str(tmp_path))).read())
    assert [(r["variant"], r["status"]) for r in summary["runs"]][:2] == [
        ("deploy.emulate=true", "FINISHED")
    ] * 2
    rows = {(r["variant"], r["stage"], r["metric"]): r for r in summary["summary"]}
    assert not [key for key in rows if key[0] == "deploy.emulate=false"]  # nothing finished there
    finished = [r for r in sweep_runs(cwd, sweep_id) if r.info.status == "FINISHED"]
    for stage, metric in [("pretrain", "eval/success_rate"), ("deploy", "deploy/control_hz")]:
        values = [
            s.data.metrics[metric]
            for s in runs_of(cwd)
            for r in finished
            if s.data.tags.get("mlflow.parentRunId") == r.info.run_id
            and s.data.tags["lever_flow.stage"] == stage
        ]
        row = rows["deploy.emulate=true", stage, metric]
        assert sorted(row["values"]) == sorted(values) and len(values) == 2
        assert row["mean"] == pytest.approx(np.mean(values)) and row["std"] == pytest.approx(
            np.std(values, ddof=1)
        )
        printed = next(
            line.split()
            for line in result.stdout.splitlines()
            if line.split()[:3] == [row["variant"], stage, metric]
        )
        assert printed[3] == f"{np.mean(values):.4g}" and printed[-1] == "2"
    logged = {a.path for a in c.list_artifacts(sweep_id, "sweep")}
    assert logged == {"sweep/summary.csv", "sweep/summary.json", "sweep/summary.png"}


def test_rerunning_a_sweep_redoes_only_what_failed(swept):
    cwd, sweep_id, _ = swept
    again = lever_flow(cwd, *("sweep", str(cwd / "tiny.yaml"), *GRID))
    assert again.returncode == 1
    assert again.stdout.count("finished in an earlier sweep") == 2
    assert again.stdout.count("deploy.emulate=false seed") == 4  # each failed one: running, then FAILED
    second = sweep_runs(cwd, sweep_id_of(again))
    assert sorted(r.data.tags["lever_flow.variant"] for r in second) == ["deploy.emulate=false"] * 2
    assert "pretrain: running" not in again.stdout


def test_a_sweep_on_a_local_ray_runs_its_variants_as_tasks(tmp_path, new_store):
    # the emulated deploy finishes; the one on a serial port that is not there fails as it starts
    grid = ("-S", "deploy.emulate=true,false")
    new_store(tmp_path)
    # in a process of its own: Ray's driver sets its SIGTERM handler, exit hooks and fault handler in the
    # process it starts in
    result = lever_flow_process(tmp_path, "sweep", tiny(tmp_path), *grid, "--executor", "ray")
    assert result.returncode == 1, result.stderr[-2000:]
    assert "2 runs submitted to Ray (2 CPUs, 1 a run)" in result.stdout
    [line] = error_lines(result)
    assert line.startswith(
        "error: 1 of 2 runs failed: deploy.emulate=false seed 0: deploy: servo bus (U2D2): "
        "no serial port /dev/ttyNOTHERE"
    ), line
    runs = {r.data.tags["lever_flow.variant"]: r for r in sweep_runs(tmp_path, sweep_id_of(result))}
    assert runs["deploy.emulate=true"].info.status == "FINISHED"  # two writers, one sqlite store
    assert runs["deploy.emulate=false"].info.status == "FAILED"
    stages = [r for r in runs_of(tmp_path) if r.data.tags.get("lever_flow.stage") == "pretrain"]
    assert {r.data.params["pretrain.agent.torch_threads"] for r in stages} == {"1"}  # its share of CPUs
    assert "RUNNING" not in {r.info.status for r in runs_of(tmp_path)}


CTRL_C = textwrap.dedent(
    """
    import signal, sys
    # Ctrl-C as in a terminal, also when the suite runs in the background (where SIGINT starts ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from lever_flow.cli import app
    app(sys.argv[1:], prog_name="lever-flow")
    """
)


def test_ctrl_c_stops_the_ray_tasks_and_leaves_no_run_running(tmp_path, new_store):
    new_store(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    args = [
        "sweep",
        tiny(tmp_path, PRETRAIN),
        "--seeds",
        "2",
        "--executor",
        "ray",
        "-S",
        "pretrain.agent.epochs=50",
    ]
    sweep = subprocess.Popen(
        [sys.executable, "-c", CTRL_C, *args], cwd=tmp_path, env=env, text=True, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    for line in sweep.stdout:  # the store exists once the runs are submitted
        if "runs submitted to Ray" in line:
            break
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # until both runs are training
        time.sleep(1)
        running = [r for r in runs_of(tmp_path) if r.data.tags.get("lever_flow.stage") == "pretrain"]
        if len(running) == 2:
            break
    assert len(running) == 2
    sweep.send_signal(signal.SIGINT)
    stdout, stderr = sweep.communicate(timeout=60)
    assert sweep.returncode == 130 and "Traceback" not in stderr, stderr
    assert error_lines(subprocess.CompletedProcess([], 130, stdout, stderr)) == [
        "error: interrupted; the sweep's runs are marked KILLED"
    ]
    runs = runs_of(tmp_path)
    assert {r.info.status for r in runs} == {"KILLED"}  # the sweep run, its workflow runs and their stages
    assert len(runs) == 5
    time.sleep(2)
    assert not session_processes(sweep.pid)  # the Ray it started (GCS, raylet, workers) went with it


def session_processes(session: int) -> list[int]:
    """Processes still alive in the session ``session`` (the sweep started one: what it started is in it)."""
    alive = []
    for pid in (int(p) for p in os.listdir("/proc") if p.isdigit()):
        try:
            if os.getsid(pid) == session:
                alive.append(pid)
        except ProcessLookupError:
            pass
    return alive
