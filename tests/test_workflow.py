"""Workflows end to end through the CLI (in this process, but where a process of its own is the point),
into a temporary MLflow store, checked with MlflowClient."""

import json
import resource
import signal
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import torch
import yaml
from helpers import BIN, ROOT, SMOKE, assert_refused, clean_env, client, lever_flow, runs_of


def stages_of(cwd: Path, run_id: str) -> dict:
    """The stage runs of workflow run ``run_id``, by stage name."""
    return {
        r.data.tags["lever_flow.stage"]: r
        for r in runs_of(cwd)
        if r.data.tags.get("mlflow.parentRunId") == run_id
    }


# ``smoke`` (conftest.py): one smoke workflow run, shared by the checks below and the CLI tests


def test_the_smoke_workflow_makes_a_parent_run_with_a_child_per_stage(smoke):
    cwd, run_id, _ = smoke
    c = client(cwd)
    parent = c.get_run(run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["lever_flow.workflow"] == "smoke"
    children = [r for r in runs_of(cwd) if r.data.tags.get("mlflow.parentRunId") == run_id]
    stages = {r.data.tags["lever_flow.stage"]: r for r in children}
    assert set(stages) == {"pretrain", "finetune", "deploy", "explain"}
    assert all(
        r.info.status == "FINISHED" and r.info.experiment_id == parent.info.experiment_id for r in children
    )
    assert "workflow.yaml" in [a.path for a in c.list_artifacts(run_id)]
    assert parent.data.tags["mlflow.source.git.commit"]


def test_a_workflows_experiment_opens_on_its_runs_in_the_mlflow_ui_with_the_workflows_description(smoke):
    import yaml

    cwd, _, _ = smoke
    tags = client(cwd).get_experiment_by_name("smoke").tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"  # MLflow 3: else the GenAI page
    described = yaml.safe_load(SMOKE.read_text())["description"]
    assert tags["mlflow.note.content"] == described


def test_each_train_stage_registers_its_policy_and_the_deploy_says_which_version_it_ran(smoke):
    cwd, run_id, _ = smoke
    c = client(cwd)
    stages = stages_of(cwd, run_id)
    registered = {s: stages[s].data.tags["lever_flow.policy_version"] for s in ("pretrain", "finetune")}
    versions = {s: c.get_model_version(*registered[s].rsplit("/", 1)) for s in registered}
    assert {v.name for v in versions.values()} == {"lever-flow-policy"}  # one model, a version per stage
    assert versions["pretrain"].version != versions["finetune"].version
    for stage, simulator in (("pretrain", "pybullet"), ("finetune", "mujoco")):
        tags = versions[stage].tags
        assert (tags["workflow"], tags["stage"], tags["simulator"]) == ("smoke", stage, simulator)
        held_out = stages[stage].data.metrics["eval/success_rate"]
        assert float(tags["held_out_success"]) == pytest.approx(held_out, abs=1e-3)
    deploy = stages["deploy"]
    assert deploy.data.tags["lever_flow.policy_version"] == registered["finetune"]
    deployed = c.get_model_version_by_alias("lever-flow-policy", "deployed")
    assert deployed.version == versions["finetune"].version
    assert deployed.tags["deploy_run"] == deploy.info.run_id
    aliases = c.get_registered_model("lever-flow-policy").aliases
    solved_all = deploy.data.metrics["deploy/success_rate"] == 1.0
    assert ("champion" in aliases) == solved_all


def test_a_stage_run_records_mlflows_system_metrics(smoke):
    cwd, run_id, _ = smoke
    deploy = stages_of(cwd, run_id)["deploy"]  # in real time on the emulator: several sampling intervals
    for metric in ("system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"):
        assert metric in deploy.data.metrics


def test_the_ui_links_of_lever_flow_open_each_experiment_on_its_runs_not_on_mlflows_genai_pages(smoke):
    from lever_flow import tracking

    cwd, run_id, _ = smoke
    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(f"sqlite:///{cwd / 'mlflow.db'}")
    try:
        links = tracking.ui_runs_links("http://127.0.0.1:5000/")
    finally:
        mlflow.set_tracking_uri(before)
    experiment = client(cwd).get_run(run_id).info.experiment_id
    runs_page = f"http://127.0.0.1:5000/#/experiments/{experiment}/runs?workflowType=machine_learning"
    assert ("smoke", runs_page) in links
    assert "Default" not in dict(links)  # MLflow's own experiment is not lever-flow's


def test_every_stage_run_records_the_torch_threads_it_ran_with(smoke):
    cwd, run_id, _ = smoke
    stages = stages_of(cwd, run_id)
    for name, run in stages.items():
        assert int(run.data.tags["lever_flow.torch_threads"]) >= 1, name
    for name, param in (("pretrain", "pretrain.agent.torch_threads"), ("explain", "explain.torch_threads")):
        assert stages[name].data.tags["lever_flow.torch_threads"] == stages[name].data.params[param]


def test_the_episodes_that_scored_a_run_are_mlflow_datasets_and_their_results_a_table(smoke):
    cwd, run_id, _ = smoke
    stages = stages_of(cwd, run_id)
    for stage, names in (
        ("pretrain", {"held-out episodes": 4, "the paper's test episodes": 5}),  # smoke.yaml's eval_episodes
        ("deploy", {"deployed episodes": 2}),  # smoke.yaml's two
    ):
        inputs = {
            i.dataset.name: i for i in client(cwd).get_run(stages[stage].info.run_id).inputs.dataset_inputs
        }
        for name, rows in names.items():
            assert {t.key: t.value for t in inputs[name].tags}["mlflow.data.context"] == "evaluation"
            assert json.loads(inputs[name].dataset.profile)["num_rows"] == rows
            columns = {c["name"] for c in json.loads(inputs[name].dataset.schema)["mlflow_colspec"]}
            assert {"seed", "start", "lever_angle", "goal"} <= columns
    table = client(cwd).download_artifacts(stages["deploy"].info.run_id, "episodes/results.json", str(cwd))
    results = json.loads(Path(table).read_text())  # MLflow's table: {"columns": [...], "data": [rows]}
    assert len(results["data"]) == 2 and {"start_goal_gap", "final_error", "success"} <= set(
        results["columns"]
    )


def test_parameters_metrics_and_artefacts_are_logged(smoke):
    cwd, run_id, _ = smoke
    c = client(cwd)
    pretrain = next(
        r
        for r in runs_of(cwd)
        if r.data.tags.get("lever_flow.stage") == "pretrain"
        and r.data.tags.get("mlflow.parentRunId") == run_id
    )
    params = pretrain.data.params
    assert params["pretrain.agent.lr_actor"] == "0.001" and params["pretrain.agent.seed"] == "3"
    assert params["pretrain.backend"] == "pybullet" and "pretrain.task.randomization.enabled" in params
    history = c.get_metric_history(pretrain.info.run_id, "train/success_rate")
    assert [m.step for m in history] == [1]
    for name in (
        "train/critic_loss",
        "train/actor_loss",
        "train/q_mean",
        "perf/env_steps_per_s",
        "eval/success_rate",
    ):
        assert name in pretrain.data.metrics
    artefacts = {a.path for a in c.list_artifacts(pretrain.info.run_id)}
    assert {"checkpoint"} <= artefacts
    assert [a.path for a in c.list_artifacts(pretrain.info.run_id, "checkpoint")] == ["checkpoint/agent.pt"]
    assert pretrain.data.tags["lever_flow.config_hash"]


def test_the_finetune_stage_starts_from_the_pretrain_policy(smoke):
    cwd, run_id, _ = smoke
    stages = stages_of(cwd, run_id)
    finetune = stages["finetune"]
    assert finetune.data.tags["lever_flow.init_from"] == stages["pretrain"].info.run_id
    assert finetune.data.params["finetune.backend"] == "mujoco"
    assert finetune.data.params["finetune.agent.lr_actor"] == "0.0008"
    assert 0 <= finetune.data.metrics["eval/zero_shot_success_rate"] <= 1
    assert "eval/zero_shot_success_rate" not in stages["pretrain"].data.metrics  # nothing to start from


def test_every_train_stage_reviews_the_paper_test_episodes(smoke):
    cwd, run_id, _ = smoke
    c = client(cwd)
    for stage in ("pretrain", "finetune"):
        run = stage_run(cwd, run_id, stage)
        for name in ("eval/final_error_mean", "eval/final_error_max", "test/success_rate"):
            assert name in run.data.metrics, (stage, name)
        logged = {a.path for a in c.list_artifacts(run.info.run_id, "test_episodes")}
        for name in (
            "errors.png",
            "trajectory.png",
            "initial_conditions.csv",
            "episodes.json",
            "episode_4.npz",
        ):
            assert f"test_episodes/{name}" in logged, (stage, name)
        recordings = [a.path for a in c.list_artifacts(run.info.run_id, "test_episodes/recordings")]
        assert recordings == [f"test_episodes/recordings/episode_{i}.rrd" for i in range(5)], stage


def headless_view(cwd: Path, *args: str, store: str = "mlflow.db"):
    """``lever-flow view`` in ``cwd`` with no display (it prints where the recording is instead of opening
    it)."""
    uri = f"sqlite:///{cwd / store}"
    no_display = {"DISPLAY": None, "WAYLAND_DISPLAY": None}
    return lever_flow(cwd, "view", *args, "--tracking-uri", uri, env=no_display)


def stage_run(cwd: Path, run_id: str, stage: str):
    """The latest run of ``stage`` in workflow run ``run_id``."""
    return next(
        r
        for r in sorted(runs_of(cwd), key=lambda r: -r.info.start_time)
        if r.data.tags.get("lever_flow.stage") == stage and r.data.tags.get("mlflow.parentRunId") == run_id
    )


def rrd_print(path: Path) -> str:
    """What ``rerun rrd print`` says of a recording (its store info holds the recording id)."""
    printed = subprocess.run([str(BIN / "rerun"), "rrd", "print", str(path)], capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    return printed.stdout


def test_view_prints_the_recording_of_a_stage_episode_when_headless(smoke):
    cwd, run_id, _ = smoke
    deploy, pretrain = (stage_run(cwd, run_id, s).info.run_id for s in ("deploy", "pretrain"))
    # a workflow run opens the first episode of its last stage with recordings unless --stage and
    # --episode say otherwise
    for args, stage, folder, episode in [
        ((run_id,), deploy, "episodes", 0),
        ((run_id, "--stage", "pretrain", "--episode", "4"), pretrain, "test_episodes", 4),
    ]:
        result = headless_view(cwd, *args)
        assert result.returncode == 0, result.stderr
        path = Path(result.stdout.strip().splitlines()[-1])
        assert path.is_file() and path.name == f"episode_{episode}.rrd"
        assert f"{stage}/{folder}/{episode}" in rrd_print(path)


def test_view_of_an_explain_stage_opens_the_explained_replay_with_its_attributions(smoke):
    cwd, run_id, _ = smoke
    deploy = stage_run(cwd, run_id, "deploy").info.run_id
    result = headless_view(cwd, run_id, "--stage", "explain")
    assert result.returncode == 0, result.stderr
    replay, attributions = (Path(line) for line in result.stdout.strip().splitlines()[-2:])
    assert replay.name == "episode_0.rrd" and attributions.name == "attributions.rrd"
    for path in (replay, attributions):  # one recording id: the viewer shows them as one recording
        assert f"{deploy}/episodes/0" in rrd_print(path)


def test_view_of_a_bad_run_stage_or_episode_is_one_line_exit_2(smoke):
    cwd, run_id, _ = smoke
    pretrain = stage_run(cwd, run_id, "pretrain").info.run_id
    for args, message in [
        (("0123abcd",), "no run '0123abcd'"),
        ((run_id, "--stage", "ghost"), "has no finished stage 'ghost'"),
        ((pretrain, "--episode", "7"), "has no episode 7 (it recorded episodes 0-4)"),  # a stage's own run
    ]:
        result = headless_view(cwd, *args)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stderr
        assert result.stdout == ""
    missing = headless_view(cwd, run_id, store="elsewhere.db")
    assert missing.returncode == 2 and "there is no MLflow store at" in missing.stderr
    assert not (cwd / "elsewhere.db").exists()


def test_the_logged_policy_loads_and_maps_the_state_to_actions(smoke, monkeypatch):
    import mlflow
    import torch

    cwd, run_id, _ = smoke
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{cwd / 'mlflow.db'}")  # restored afterwards
    mlflow.set_tracking_uri(f"sqlite:///{cwd / 'mlflow.db'}")
    pretrain = next(r for r in runs_of(cwd) if r.data.tags.get("lever_flow.stage") == "pretrain")
    models = mlflow.search_logged_models(experiment_ids=[pretrain.info.experiment_id], output_format="list")
    model = next(m for m in models if m.source_run_id == pretrain.info.run_id)
    policy = mlflow.pytorch.load_model(model.model_uri)
    actions = policy(torch.zeros(3, 20))
    assert actions.shape == (3, 4) and actions.abs().max() <= 1


def test_the_deploy_stage_runs_the_finetuned_policy_on_the_emulator(smoke):
    import numpy as np

    from lever_flow.episodes.record import EpisodeRecord

    cwd, run_id, _ = smoke
    stages = stages_of(cwd, run_id)
    deploy = stages["deploy"]
    assert deploy.data.tags["lever_flow.policy_from"] == stages["finetune"].info.run_id
    metrics = deploy.data.metrics
    assert 0.0 <= metrics["deploy/success_rate"] <= 1.0 and metrics["deploy/final_error_mean"] > 0
    assert 15 < metrics["deploy/control_hz"] <= 21 and 0.045 < metrics["deploy/worst_period"] < 0.2
    c = client(cwd)
    logged = {a.path for a in c.list_artifacts(deploy.info.run_id, "episodes")}
    assert {"episodes/episode_0.npz", "episodes/episode_1.npz", "episodes/episodes.json"} <= logged
    local = c.download_artifacts(deploy.info.run_id, "episodes/episode_1.npz", str(cwd))
    record = EpisodeRecord.load(local)
    assert record.states.shape == (11, 20) and record.actions.shape == (10, 4)
    assert record.states[0, 18] == pytest.approx(-0.4, abs=0.01)  # the lever where the episode put it
    assert np.allclose(record.states[0, 12:14], [0.2, 0.05], atol=1e-6)
    assert np.allclose(record.states[0, :4], [np.arctan2(0.05, 0.2), -1.0, 0.7, 0.3], atol=0.03)  # home
    said = Path(c.download_artifacts(deploy.info.run_id, "emulator.log", str(cwd))).read_text().splitlines()
    for servo_id in (11, 12, 13, 14, 15):  # the torque went on for the episodes and off at the end
        assert said.index(f"torque {servo_id} off") > said.index(f"torque {servo_id} on")
        assert said[::-1].index(f"torque {servo_id} off") < said[::-1].index(f"torque {servo_id} on")


def test_a_deploy_without_its_hardware_fails_in_one_line_and_leaves_no_run_running(smoke):
    cwd, run_id, _ = smoke
    missing = "deploy.hardware.dynamixel_port=/dev/ttyNOTHERE"
    result = lever_flow(
        cwd, "stage", "deploy", "--run-id", run_id, "-S", "deploy.emulate=false", "-S", missing
    )
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: deploy: servo bus (U2D2): no serial port /dev/ttyNOTHERE")
    deploys = [r for r in runs_of(cwd) if r.data.tags.get("lever_flow.stage") == "deploy"]
    assert "FAILED" in {r.info.status for r in deploys} and "RUNNING" not in {r.info.status for r in deploys}


@pytest.mark.parametrize("stop", ["ctrl-c", "hardware-fault"])
def test_the_episodes_a_deploy_finished_before_it_stopped_are_logged_on_its_run(smoke, monkeypatch, stop):
    from envs.hardware.errors import HardwareError
    from lever_flow import tracking
    from lever_flow.workflow import engine
    from lever_flow.workflow.errors import WorkflowError
    from lever_flow.workflow.kinds import Upstream
    from lever_flow.workflow.stages import deploy as deploy_stage

    error, raised = {
        "ctrl-c": (KeyboardInterrupt(), KeyboardInterrupt),
        "hardware-fault": (HardwareError("servo 12 (joint2) does not answer sync read"), WorkflowError),
    }[stop]
    cwd, run_id, _ = smoke
    uri = f"sqlite:///{cwd / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    real, started = deploy_stage.run_episode, []

    def stops_in_the_second_episode(*args, **kwargs):
        started.append(True)
        if len(started) == 2:
            raise error
        return real(*args, **kwargs)

    monkeypatch.setattr(deploy_stage, "run_episode", stops_in_the_second_episode)
    params = engine.workflow_of_run(run_id, (), uri).stage_params("deploy")
    finetune = stages_of(cwd, run_id)["finetune"].info.run_id
    tracking.configure(uri)
    experiment = client(cwd).get_run(run_id).info.experiment_id
    with pytest.raises(raised), mlflow.start_run(experiment_id=experiment) as run:
        deploy_stage.run_deploy_stage(params, [Upstream("finetune", "train", finetune)])
    logged = {a.path for a in client(cwd).list_artifacts(run.info.run_id, "episodes")}
    assert "episodes/episode_0.npz" in logged and "episodes/episode_1.npz" not in logged, logged
    assert "episodes/episodes.json" in logged  # the finished episode's summary, for review
    assert client(cwd).get_run(run.info.run_id).info.status in ("FAILED", "KILLED")


def test_an_unchanged_rerun_is_cached_and_force_reruns_a_stage(smoke):
    cwd, run_id, _ = smoke
    again = lever_flow(cwd, "run", str(SMOKE), "-S", "pretrain.agent.seed=3", "--force", "finetune")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "pretrain: cached" in again.stdout and "finetune: running" in again.stdout
    assert "deploy: running" in again.stdout  # a hardware stage is never cached
    assert "explain: running" in again.stdout  # ...nor what depends on its fresh episodes
    listing = lever_flow(cwd, "runs")
    assert listing.returncode == 0 and "CACHED" in listing.stdout and "smoke" in listing.stdout


def test_a_workflow_file_that_is_not_utf8_is_one_line_naming_its_line(tmp_path):
    (tmp_path / "latin.yaml").write_bytes(
        "name: x\ndescription: caf\xe9\nstages:\n  a: {kind: train}\n".encode("latin-1")
    )
    result = lever_flow(tmp_path, "run", "latin.yaml", "--dry-run")
    assert (
        result.returncode == 2 and result.stderr.strip() == "error: latin.yaml:2: not UTF-8 text (byte 0xe9)"
    ), result.stderr


def test_an_unsafe_limit_is_refused_by_a_dry_run_too(tmp_path):
    message = "stages.d.params.hardware: max_step=-1.0 must be positive and at most 0.5"
    assert_refused(tmp_path, DEPLOY, ["d.hardware.max_step=-1"], message, ["run", "--dry-run"])


DEPLOY = "name: x\nstages:\n  a: {kind: train}\n  d:\n    kind: deploy\n    needs: [a]\n"
TRAIN = "name: x\nstages:\n  a: {kind: train}\n"
EXPLAIN = DEPLOY + "  e:\n    kind: explain\n    needs: [d]\n"


@pytest.mark.parametrize(
    ("content", "overrides", "message"),
    [
        ("name: x\nstages:\n  a: {kind: train\n", [], "not valid YAML"),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    colour: red\n",
            [],
            ":5: stages.a.colour: unknown key",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {lr_actor: fast}\n",
            [],
            ":6: stages.a.params.agent.lr_actor: Input should be a valid number",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {test_episodes: 0}\n",
            [],
            ":6: stages.a.params.agent: test_episodes=0 must be positive",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n"
            "      collector: {workers: 3, backend: ray}\n",
            [],
            ":6: stages.a.params.collector: episodes_per_cycle=2 cannot be split evenly over workers=3",
        ),
        (
            "name: x\nstages:\n  a: {kind: train, needs: [b]}\n  b: {kind: train, needs: [a]}\n",
            [],
            ":4: stages.b.needs: stages form a cycle: a -> b -> a",
        ),
        (
            "name: x\nstages:\n  a: {kind: train, needs: [ghost]}\n",
            [],
            ":3: stages.a.needs: stage 'a' needs unknown stage 'ghost'",
        ),
        ("name: x\nstages:\n  a: {kind: train}\n", ["b.agent.seed=1"], "'b' is not a stage"),
        ("name: x\nstages:\n  a: {kind: teleport}\n", [], ":3: stages.a.kind: unknown kind 'teleport'"),
        ("name: x\nstages: {}\n", [], ":2: stages: Dictionary should have at least 1 item"),
        (  # PyBullet cannot randomise dynamics: refused here, not after the stages before it have trained
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n"
            "      task: {randomization: {enabled: true}}\n",
            [],
            ":6: stages.a.params.task.randomization.enabled: backend pybullet cannot randomise dynamics",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      backend: mujoco\n"
            "      task: {randomization: {enabled: true}}\n",
            ["a.backend=pybullet"],
            ":7: stages.a.params.task.randomization.enabled: backend pybullet cannot randomise dynamics",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n",
            ["a.task.randomization.enabled=true"],
            "bad.yaml -S a.task.randomization.enabled=true: stages.a.params.task.randomization.enabled: ",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {seed: -1}\n",
            [],
            ":6: stages.a.params.agent: seed=-1 must not be negative",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {epochs: true}\n",
            [],
            ":6: stages.a.params.agent.epochs: Input should be a valid integer (got True)",
        ),
        (  # an emulator fault the emulator does not know, or one for the real arm
            "name: x\nstages:\n  t: {kind: train}\n  d: {kind: deploy, needs: [t]}\n",
            ["d.emulator_faults=[servo-err:12]"],
            "stages.d.params.emulator_faults: fault 'servo-err:12': expected KIND[:ID][@SECONDS]",
        ),
        (
            "name: x\nstages:\n  t: {kind: train}\n  d: {kind: deploy, needs: [t]}\n",
            ["d.emulator_faults=[lever-rail]", "d.emulate=false"],
            "stages.d.params: emulator_faults need emulate: true",
        ),
        ("name: x\nstages:\n  a: {kind: train}\n  a: {kind: deploy}\n", [], "bad.yaml:4: duplicate key 'a'"),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {seed: 1, seed: 2}\n",
            [],
            "bad.yaml:6: duplicate key 'seed'",
        ),
        ("name: ''\nstages:\n  a: {kind: train}\n", [], ":1: name: String should have at least 1 character"),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params: 3\n",
            ["a.agent.seed=1"],
            ":5: stages.a.params: Input should be a valid dictionary (got 3)",
        ),
        ("name: x\nstages: [a, b]\n", ["a.b=1"], ":2: stages: Input should be a valid dictionary"),
        (
            "name: x\nstages:\n  a: {kind: train}\n",
            ["a.agent.seed=[1"],
            "error: override 'a.agent.seed=[1': value is not valid YAML (expected ',' or ']', but got",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n",
            ["a=1"],
            "a key inside a stage's params (e.g. a.agent.seed=1)",
        ),
        (  # what an override sets is named by the override, not by a line of the file
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {epochs: 1}\n",
            ["a.agent.sed=1"],
            "bad.yaml -S a.agent.sed=1: stages.a.params.agent.sed: unknown key",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: {epochs: 1}\n",
            ["a.agent.test_episodes=0"],
            "bad.yaml:6 with -S a.agent.test_episodes=0: stages.a.params.agent: test_episodes=0 must be",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n",
            ["a.collector.workers=3", "a.collector.backend=ray"],
            "bad.yaml -S a.collector.workers=3 -S a.collector.backend=ray: stages.a.params.collector: ",
        ),
        (
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      agent: 3\n",
            ["a.agent.seed=1"],
            ":6: stages.a.params.agent: not a group of parameters (got 3), so override 'a.agent.seed=1'",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  d:\n    kind: deploy\n    needs: [a]\n    params:\n"
            "      episodes: [{goal: 3}]\n",
            [],
            ":8: stages.d.params.episodes: episode 0: reset option goal=3 is outside [-1.0, 1.0] rad",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  d:\n    kind: deploy\n    needs: [a]\n"
            "    params: {episodes: [{goal: 0.3}, {goal: -0.3}]}\n"
            "  e:\n    kind: explain\n    needs: [d]\n    params:\n      explained_episode: 2\n",
            [],
            ":12: stages.e.params.explained_episode: episode 2 is not among the 2 episodes (0-1) of deploy "
            "stage 'd'",
        ),
        (  # a task no episode can be drawn from: rejection sampling of start and goal would never end
            "name: x\nstages:\n  a:\n    kind: train\n    params:\n      task: {min_start_goal_gap: 2.5}\n",
            [],
            "stages.a.params.task: min_start_goal_gap=2.5 must be at least 0 and less than 2 x angle_range",
        ),
        ("name: x\nstages:\n  a: {kind: train}\n", ["a.task.horizon=0"], "task: horizon=0 must be positive"),
        (  # a stage runs on the output of a stage of another kind (kinds.StageKind.needs)
            "name: x\nstages:\n  a: {kind: train}\n  e:\n    kind: explain\n    needs: [a]\n",
            [],
            ":6: stages.e.needs: the explain stage needs a deploy stage (add one to its needs)",
        ),
        (
            "name: x\nstages:\n  d: {kind: deploy}\n",
            [],
            ":3: stages.d.needs: the deploy stage needs a train stage",
        ),
        # numbers and names the schema let through before
        (TRAIN, ["a.agent.lr_actor=.nan"], "stages.a.params.agent.lr_actor: Input should be a finite number"),
        (TRAIN, ["a.task.action_scale=.inf"], "stages.a.params.task.action_scale: Input should be a finite"),
        (TRAIN, ["a.agent.gamma=1.5"], "stages.a.params.agent: gamma=1.5 must be in (0, 1)"),
        (TRAIN, ["a.agent.polyak=-0.1"], "stages.a.params.agent: polyak=-0.1 must be in [0, 1]"),
        (TRAIN, ["a.agent.random_eps=2"], "stages.a.params.agent: random_eps=2.0 must be in [0, 1]"),
        (
            TRAIN,
            ["a.agent.upstream_replay_share=.nan"],
            "agent.upstream_replay_share: Input should be a finite",
        ),
        (
            TRAIN,
            ["a.eval_episodes=1000000000"],
            "stages.a.params.eval_episodes: Input should be less than or",
        ),
        (TRAIN, ["a.agent.buffer_size=1000000000000"], "buffer_size=1000000000000 is more than 100,000,000"),
        (TRAIN, ["a.task.horizon=100000000"], "task: horizon=100000000 is more than 10,000 steps"),
        (
            "name: x\nstages:\n  pre'train: {kind: train}\n",
            [],
            "bad.yaml:3: stages.pre'train: stage name \"pre'train\" must be 1 to 100 letters, digits",
        ),
        (
            "name: " + "x" * 600 + "\nstages:\n  a: {kind: train}\n",
            [],
            "name: String should have at most 100",
        ),
        (  # a billion-laughs file: each alias list holds nine of the one before
            "a: &a [x, x, x, x, x, x, x, x, x]\n"
            + "".join(f"{n}: &{n} [{', '.join([f'*{p}'] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi"))
            + "name: x\nstages:\n  a: {kind: train}\n",
            [],
            "bad.yaml:2: YAML aliases (*name) are not allowed in a workflow file",
        ),
        (
            "name: x\nstages:\n  a: {kind: train, params: " + "[" * 5000 + "]" * 5000 + "}\n",
            [],
            "bad.yaml:3: nested more than 40 levels deep",
        ),
        # safety limits: a negative step would drive every joint 1 rad a step past its limits
        (DEPLOY, ["d.hardware.max_step=-1"], "stages.d.params.hardware: max_step=-1.0 must be positive"),
        (
            DEPLOY,
            ["d.hardware.lever_timeout=.inf"],
            "hardware.lever_timeout: Input should be a finite number",
        ),
        (DEPLOY, ["d.hardware.max_step=.nan"], "stages.d.params.hardware.max_step: Input should be a finite"),
        (
            DEPLOY,
            ["d.hardware.lever_timeout=30"],
            "hardware: lever_timeout=30.0 must be positive and at most 1",
        ),
        (
            DEPLOY,
            ["d.hardware.max_step=0.3"],
            "hardware: max_step=0.3 rad is more than an XM430 can turn in one control period (4.8 rad/s",
        ),
        (
            DEPLOY,
            ["d.task.action_scale=0.15"],
            "task.action_scale=0.15 rad is more than hardware.max_step=0.1 rad: the arm would clip",
        ),
        # settings past what a user could mean: minutes of CPU for nothing, or a failure much later
        (
            EXPLAIN,
            ["e.second_estimator.max_evals=1000000000"],
            "max_evals: Input should be less than or equal",
        ),
        (EXPLAIN, ["e.second_estimator.background_samples=10000000"], "background_samples: Input should be"),
        (
            EXPLAIN,
            ["e.torch_threads=100000"],
            "stages.e.params.torch_threads: torch_threads=100000 is more than",
        ),
        (
            TRAIN,
            ["a.agent.torch_threads=200"],
            "stages.a.params.agent.torch_threads: torch_threads=200 is more",
        ),
        (
            TRAIN,
            ["a.agent.buffer_size=99000000"],
            "stages.a.params.agent.buffer_size: buffer_size=99,000,000",
        ),
        # names: the experiment's, a path component; and not an experiment lever-flow keeps
        (
            "name: ../../x\nstages:\n  a: {kind: train}\n",
            [],
            ":1: name: workflow name '../../x' must be letters",
        ),
        ("name: 'a\"b'\nstages:\n  a: {kind: train}\n", [], "workflow name 'a\"b' must be letters, digits"),
        (
            "name: deploys\nstages:\n  a: {kind: train}\n",
            [],
            "workflow name 'deploys' is an experiment lever-flow",
        ),
        (
            DEPLOY,
            ["d.emulator_reality=slippery"],
            "emulator_reality: no reality profile 'slippery' (profiles:",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_no_run(tmp_path, content, overrides, message):
    assert_refused(tmp_path, content, overrides, message, ["run"])  # on the default store in tmp_path
    assert not (tmp_path / "mlflow.db").exists() or not runs_of(tmp_path)


def test_an_empty_params_is_no_params_and_an_override_applies(tmp_path):
    from lever_flow.agent.config import AgentConfig
    from lever_flow.workflow.loader import load_workflow

    workflow = tmp_path / "empty.yaml"
    workflow.write_text("name: x\nstages:\n  a:\n    kind: train\n    params:\n")
    assert load_workflow(workflow).stage_params("a").agent == AgentConfig()
    assert load_workflow(workflow, ["a.agent.seed=1"]).stage_params("a").agent.seed == 1


def test_yaml_numbers_load_as_parameters_and_booleans_are_not_integers(tmp_path):
    from lever_flow.workflow.errors import WorkflowError
    from lever_flow.workflow.loader import load_workflow

    workflow = tmp_path / "numbers.yaml"
    workflow.write_text(
        "name: x\nstages:\n  a:\n    kind: train\n    params:\n"
        "      agent: {epochs: 3, lr_actor: 1.0e-3, lr_critic: 1, hidden_sizes: [64, 64]}\n"
    )
    agent = load_workflow(workflow, ["a.agent.noise_eps=5e-2"]).stage_params("a").agent  # 5e-2: a YAML string
    assert (agent.epochs, agent.lr_actor, agent.lr_critic, agent.noise_eps) == (3, 1e-3, 1.0, 0.05)
    assert agent.hidden_sizes == (64, 64)
    for override in ("a.agent.seed=false", "a.agent.hidden_sizes=[true]", "a.collector.workers=true"):
        with pytest.raises(WorkflowError, match="Input should be a valid integer"):
            load_workflow(workflow, [override])


@pytest.fixture
def not_mlflow(tmp_path_factory):
    """A web server on loopback that is not MLflow: it serves a directory with only a ``health`` file, so
    it answers ``wait_until_healthy`` and 404 to MLflow's API."""
    from servers import free_port, wait_until_healthy

    served = tmp_path_factory.mktemp("not_mlflow")
    (served / "health").write_text("OK")
    url = f"http://127.0.0.1:{free_port()}"
    server = subprocess.Popen(
        [sys.executable, "-m", "http.server", url.rsplit(":", 1)[1], "--bind", "127.0.0.1"],
        cwd=served,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_until_healthy(url, server, timeout=30)
        yield url
    finally:
        server.terminate()
        server.wait(timeout=30)


NO_SERVER = "error: no MLflow server answers at {uri} ("
NOT_MLFLOW = "error: {uri} is not an MLflow tracking server (HTTP 404"


@pytest.mark.parametrize(
    ("command", "server", "message"),
    [("runs", "nothing", NO_SERVER), ("runs", "not_mlflow", NOT_MLFLOW), ("run", "nothing", NO_SERVER)],
    ids=["runs-nothing-there", "runs-not-mlflow", "run-nothing-there"],
)
def test_a_tracking_uri_where_no_mlflow_answers_is_one_line_at_once(
    tmp_path, request, command, server, message
):
    from servers import free_port

    uri = f"http://127.0.0.1:{free_port()}" if server == "nothing" else request.getfixturevalue(server)
    args = ("run", str(SMOKE)) if command == "run" else ("runs",)
    # a minute at most: MLflow's client alone retries a refused connection for minutes
    result = lever_flow(tmp_path, *args, "--tracking-uri", uri, timeout=60)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith(message.format(uri=uri)), lines[0]
    assert not list(tmp_path.iterdir())  # no local store made instead


@pytest.mark.parametrize("workflow", [SMOKE, ROOT / "workflows" / "paper.yaml"], ids=["smoke", "paper"])
def test_dry_run_prints_the_plan_and_runs_nothing(tmp_path, workflow):
    result = lever_flow(tmp_path, "run", str(workflow), "--dry-run")
    assert result.returncode == 0
    assert result.stdout.splitlines() == [
        "pretrain: train",
        "finetune: train <- pretrain",
        "deploy: deploy <- finetune",
        "explain: explain <- deploy",
    ]
    assert not (tmp_path / "mlflow.db").exists()


def test_the_paper_workflow_trains_with_the_papers_table_on_its_budget_read_as_cycles():
    # the paper's table everywhere (AgentConfig's defaults); the budget read as the HER reference code's
    # cycles of 2 episodes (30 an epoch) at its 40 updates a cycle, as benchmarks/learning.py's cycles30
    # measures it; its fine-tune (20 updates a cycle) changes what the paper (and our replay share) says, and
    # adds what holds on arms it never trained on: a memory of 2 actions, 5-step returns, a third of its
    # episodes a step late, a quarter of each batch from the pretraining's replay, over 30 epochs (1,800
    # episodes; docs/benchmarks.md, "Arms it never trained on")
    import dataclasses

    from envs.task import TaskConfig
    from lever_flow.agent.config import AgentConfig, CollectorConfig
    from lever_flow.workflow.loader import load_workflow

    paper = load_workflow(ROOT / "workflows" / "paper.yaml")
    pretrain, finetune = paper.stage_params("pretrain"), paper.stage_params("finetune")
    budget = {"episodes_per_epoch": 60}  # at the reference code's 40 updates a cycle, the default
    assert (pretrain.backend, pretrain.task) == ("pybullet", TaskConfig())
    assert pretrain.agent == AgentConfig(**budget)
    assert pretrain.collector == CollectorConfig()
    assert pretrain.agent.epochs * pretrain.agent.cycles_per_epoch == 50 * 30  # 3000 episodes
    changed = {
        f.name: getattr(finetune.agent, f.name)
        for f in dataclasses.fields(AgentConfig)
        if getattr(finetune.agent, f.name) != getattr(AgentConfig(), f.name)
    }
    assert changed == {
        "epochs": 30,
        **budget,
        "updates_per_cycle": 20,
        "lr_actor": 8e-4,
        "lr_critic": 8e-4,
        "upstream_replay_share": 0.25,
        "n_step": 5,
        "previous_actions": 2,
    }
    assert finetune.backend == "mujoco" and finetune.task.randomization.enabled
    assert finetune.task.randomization.action_delay_probability == 0.3


def _engine_in(tmp_path, monkeypatch, new_store):
    """The engine in-process on a temporary store, with a stage runner we can make fail."""
    from lever_flow.workflow import engine
    from lever_flow.workflow.loader import load_workflow

    new_store(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")  # restored afterwards
    real = engine._stage_runner
    failure = {}

    def runner(kind):
        def run(params, upstream):
            if getattr(params, "backend", None) == "mujoco" and "exception" in failure:
                raise failure["exception"]
            return real(kind)(params, upstream)

        return run

    monkeypatch.setattr(engine, "_stage_runner", runner)
    # the smoke workflow's first two stages: a failure in the second, then resuming it, is the point
    document = yaml.safe_load(SMOKE.read_text())
    document["stages"] = {name: document["stages"][name] for name in ("pretrain", "finetune")}
    workflow = tmp_path / "two_stages.yaml"
    workflow.write_text(yaml.safe_dump(document))
    return engine, load_workflow(workflow), failure


@pytest.mark.parametrize(
    ("exception", "status"), [(RuntimeError("boom"), "FAILED"), (KeyboardInterrupt(), "KILLED")]
)
def test_a_failed_or_interrupted_workflow_is_marked_and_resumes_from_its_first_unfinished_stage(
    tmp_path, monkeypatch, new_store, exception, status
):
    engine, loaded, failure = _engine_in(tmp_path, monkeypatch, new_store)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    failure["exception"] = exception
    with pytest.raises(type(exception)):
        engine.run_workflow(loaded, tracking_uri=uri, echo=lambda line: None)
    runs = runs_of(tmp_path)
    parent = next(r for r in runs if "lever_flow.workflow" in r.data.tags)
    stages = {r.data.tags["lever_flow.stage"]: r for r in runs if "lever_flow.stage" in r.data.tags}
    assert parent.info.status == status and stages["finetune"].info.status in ("FAILED", "KILLED")
    assert stages["pretrain"].info.status == "FINISHED"
    assert not [r for r in runs if r.info.status == "RUNNING"]
    del failure["exception"]
    said = []
    engine.run_workflow(loaded, tracking_uri=uri, resume_run_id=parent.info.run_id, echo=said.append)
    assert said[0].startswith("pretrain: finished earlier") and said[1].startswith("finetune: running")
    assert client(tmp_path).get_run(parent.info.run_id).info.status == "FINISHED"


def test_a_stage_reruns_inside_an_existing_workflow_run(smoke):
    cwd, run_id, _ = smoke
    result = lever_flow(cwd, "stage", "finetune", "--run-id", run_id)
    assert result.returncode == 0, result.stderr[-2000:]
    finetunes = [
        r
        for r in runs_of(cwd)
        if r.data.tags.get("lever_flow.stage") == "finetune"
        and r.data.tags.get("mlflow.parentRunId") == run_id
    ]
    assert len(finetunes) == 2
    for args, message in [
        (("stage", "finetune", "--run-id", "0123abcd"), "no workflow run '0123abcd'"),
        (("stage", "ghost", "--run-id", run_id), "no stage 'ghost'"),
        (  # a refused override is named by the workflow run it was given for
            ("stage", "explain", "--run-id", run_id, "-S", "explain.explained_episode=9"),
            f"error: <workflow run {run_id}>/workflow.yaml -S explain.explained_episode=9: stages.explain.",
        ),
        (("run", str(SMOKE), "--resume", "0123abcd"), "no workflow run '0123abcd'"),
    ]:
        bad = lever_flow(cwd, *args)
        lines = [line for line in bad.stderr.splitlines() if line.strip()]
        assert bad.returncode == 2 and len(lines) == 1 and message in lines[0], bad.stderr


def test_a_missing_upstream_artefact_is_one_line_and_starts_no_run(smoke):
    from urllib.parse import urlparse

    cwd, run_id, _ = smoke
    pretrain = stages_of(cwd, run_id)["pretrain"]
    checkpoint = Path(urlparse(pretrain.info.artifact_uri).path) / "checkpoint" / "agent.pt"
    aside = checkpoint.with_name("agent.pt.aside")
    before = len(runs_of(cwd))
    checkpoint.rename(aside)  # put back afterwards: the other checks share this workflow run
    try:
        bad = lever_flow(cwd, "stage", "finetune", "--run-id", run_id)
    finally:
        aside.rename(checkpoint)
    lines = [line for line in bad.stderr.splitlines() if line.strip()]
    assert bad.returncode == 2 and len(lines) == 1 and "has no checkpoint/agent.pt artefact" in lines[0], (
        bad.stderr
    )
    assert len(runs_of(cwd)) == before


def test_runs_says_there_are_none_in_a_store_with_only_another_tools_runs(tmp_path, new_store):
    new_store(tmp_path)
    c = client(tmp_path)
    c.set_terminated(c.create_run("0").info.run_id)  # e.g. a notebook's run in the Default experiment
    result = lever_flow(tmp_path, "runs")
    assert result.returncode == 0 and result.stdout.strip() == "no workflow runs yet", result.stdout


def processes() -> list[tuple[int, int, int]]:
    """(pid, parent pid, process group) of every process that is not a zombie."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] != "Z":
            found.append((int(proc.name), int(fields[1]), int(fields[2])))
    return found


@pytest.mark.parametrize(("stop", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_ui_serves_the_mlflow_ui_on_the_current_store_and_leaves_no_worker_when_stopped(tmp_path, stop, code):
    from servers import free_port, wait_until_healthy

    port = free_port()
    server = subprocess.Popen(
        [str(BIN / "lever-flow"), "ui", "--port", str(port)],
        cwd=tmp_path,
        env=clean_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL),  # as a terminal's, also under nohup
    )
    try:
        wait_until_healthy(f"http://127.0.0.1:{port}", server, timeout=60)
        (group,) = [pid for pid, parent, _ in processes() if parent == server.pid]  # MLflow's server
        assert len([pid for pid, _, g in processes() if g == group]) >= 2  # ...and its workers
    finally:
        server.send_signal(stop)
        server.communicate(timeout=30)
    assert server.returncode == code
    assert (tmp_path / "mlflow.db").exists()
    assert [pid for pid, _, g in processes() if g == group] == []


def on_a_full_disk() -> None:
    """The kernel's limit on file size (RLIMIT_FSIZE), 3 MB: a checkpoint's write fails as on a full disk,
    and the store's small files (its database) still fit."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead of killing
    _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, hard))


def test_a_stage_that_cannot_write_to_a_full_disk_fails_in_one_line_and_leaves_its_runs_failed(
    tmp_path, new_store
):
    new_store(tmp_path)  # 1 MB: the store's small files still fit
    workflow = tmp_path / "tiny.yaml"
    workflow.write_text(
        "name: tiny\nstages:\n  pretrain:\n    kind: train\n    params:\n"
        "      agent: {epochs: 1, episodes_per_epoch: 2, updates_per_cycle: 2, test_episodes: 1,\n"
        "              batch_size: 16}\n"
        "      eval_episodes: 2\n      task: {horizon: 10}\n"
    )
    result = subprocess.run(  # the limit is on a process: the command's own
        [str(BIN / "lever-flow"), "run", str(workflow)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=clean_env(),
        preexec_fn=on_a_full_disk,
    )
    lines = [line for line in result.stderr.splitlines() if line.strip() and "%|" not in line]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: stage pretrain: OSError: [Errno 27] cannot write the checkpoint: ")
    assert "--resume" in lines[0] and "Traceback" not in result.stderr
    assert {r.info.status for r in runs_of(tmp_path)} == {"FAILED"}
    assert not list(tmp_path.rglob(".*.partial"))


def test_the_grasp_start_share_a_workflow_sets_reaches_every_env_of_its_stage_as_mlflow_logged_it(
    tmp_path, monkeypatch, new_store
):
    from envs.pybullet_sim import LeverPyBulletEnv
    from lever_flow.workflow import engine
    from lever_flow.workflow.loader import load_workflow
    from lever_flow.workflow.stages import train as train_stage

    new_store(tmp_path)
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    shares = []

    class Recorded(LeverPyBulletEnv):
        def __init__(self, config, render_mode=None):
            shares.append(config.grasp_start_probability)
            super().__init__(config, render_mode)

    monkeypatch.setattr(train_stage, "env_class", lambda backend: Recorded)
    document = yaml.safe_load(SMOKE.read_text())
    pretrain = document["stages"]["pretrain"]
    pretrain["params"]["task"] = {"grasp_start_probability": 0.2}
    document["stages"] = {"pretrain": pretrain}
    workflow = tmp_path / "pretrain.yaml"
    workflow.write_text(yaml.safe_dump(document))
    engine.run_workflow(load_workflow(workflow), tracking_uri=uri, echo=lambda line: None)
    stage = next(r for r in runs_of(tmp_path) if r.data.tags.get("lever_flow.stage") == "pretrain")
    logged = float(stage.data.params["pretrain.task.grasp_start_probability"])
    # the collector's, the test episodes' and the held-out episodes' envs: all of them
    assert len(shares) > 3 and set(shares) == {logged} == {0.2}


def test_deploy_and_explain_load_the_policy_model_a_train_run_logged_and_name_a_run_without_one(
    tmp_path, monkeypatch, new_store
):
    from envs.task import REWARD_RANGE, compute_reward
    from lever_flow import tracking
    from lever_flow.agent.agent import Agent, on_tensors
    from lever_flow.agent.config import AgentConfig
    from lever_flow.workflow import artefacts, registry
    from lever_flow.workflow.errors import WorkflowError
    from lever_flow.workflow.stages.train import log_policy

    new_store(tmp_path)
    monkeypatch.chdir(tmp_path)
    tracking.configure(f"sqlite:///{tmp_path / 'mlflow.db'}")
    agent = Agent(AgentConfig(hidden_sizes=(8,)), 19, 1, 4, 5, REWARD_RANGE, on_tensors(compute_reward))
    agent.observation_normalizer.update(torch.randn(40, 19) * 2 + 1)
    with mlflow.start_run() as current:  # what a train stage logs now: the model, and no checkpoint here
        log_policy(agent)
    with mlflow.start_run() as empty:
        pass
    logged = {a.path for a in mlflow.MlflowClient().list_artifacts(current.info.run_id)}
    assert artefacts.CHECKPOINT.split("/")[0] not in logged
    states = torch.randn(6, 20)
    policy = registry.train_run_policy(current.info.run_id, str(tmp_path / "current"))
    assert torch.equal(policy(states), agent.state_policy()(states))
    with pytest.raises(WorkflowError, match=f"the policy of train run {empty.info.run_id}: "):
        registry.train_run_policy(empty.info.run_id, str(tmp_path / "empty"))
