"""The command line as a user meets it: each command in this process (helpers.lever_flow), and in a
process of its own where that is what a check is about (the installed script, signals, a real port, what
reaches the terminal)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import PRETRAIN, lever_flow, lever_flow_process, tiny

BIN = Path(sys.executable).parent


def unboxed(stderr: str) -> str:
    """An error as one line: typer wraps the message in a box."""
    return " ".join(stderr.replace("│", " ").split())


def test_help_lists_the_commands():
    result = lever_flow_process(None, "--help")  # the installed console script itself
    assert result.returncode == 0
    assert "oracle" in result.stdout


def test_oracle_prints_each_episodes_error():
    # pybullet prints its build time from C, on import and on connect: only a process of its own shows
    # what reaches the terminal
    result = lever_flow_process(None, "oracle", "--episodes", "3", "--seed", "7")
    assert result.returncode == 0, result.stderr
    rows = [line for line in result.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) == 3
    assert all(float(row.split()[4]) >= 0 for row in rows)
    assert "success rate" in result.stdout
    assert "pybullet build time" not in result.stdout + result.stderr


def test_bad_option_is_one_clear_line():
    result = lever_flow(None, "oracle", "--start", "midair")
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "midair" in result.stderr


def test_oracle_runs_in_mujoco():
    result = lever_flow(None, "oracle", "--backend", "mujoco", "--episodes", "2")
    assert result.returncode == 0, result.stderr
    assert "success rate" in result.stdout


def test_randomisation_outside_mujoco_is_refused_in_one_line():
    result = lever_flow(None, "oracle", "--randomize")
    assert result.returncode == 2
    assert "needs --backend mujoco" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no checkpoint at {path}"),
        (b"not a checkpoint\n", "{path}: not a lever-flow checkpoint (UnpicklingError)"),
        (
            {"weights": [1.0]},
            "{path}: not a lever-flow checkpoint (it has no config, sizes, reward_range, loss,",
        ),
    ],
    ids=["missing", "another-file", "another-torch-file"],
)
def test_train_resume_from_what_is_not_a_checkpoint_is_one_clear_line(tmp_path, content, message):
    path = tmp_path / "agent.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        torch.save(content, path)
    result = lever_flow(None, "train", "--resume", "--checkpoint", str(path), "--epochs", "1")
    assert result.returncode == 2, result.stderr
    said = unboxed(result.stderr)
    assert message.format(path=path) in said and "Traceback" not in result.stderr, result.stderr


def test_train_resume_trains_a_checkpoint_on_to_its_epochs_with_its_own_settings(tmp_path):
    from envs.pybullet_sim import LeverPyBulletEnv
    from lever_flow.agent.agent import make_agent
    from lever_flow.agent.checkpoint import read_checkpoint, save_checkpoint
    from lever_flow.agent.config import AgentConfig

    path = tmp_path / "agent.pt"
    env = LeverPyBulletEnv()
    # untrained, on a budget of seconds (the command's default epoch takes a quarter of a minute)
    own = AgentConfig(
        seed=3, epochs=1, algorithm="td3", episodes_per_epoch=2, updates_per_cycle=2, test_episodes=1
    )
    save_checkpoint(make_agent(env, own), path)
    env.close()
    result = lever_flow(None, "train", "--resume", "--checkpoint", str(path))
    assert result.returncode == 0, result.stderr
    assert f"resuming {path} at epoch 0 of 1" in result.stdout and "epoch   1" in result.stdout
    trained = read_checkpoint(path)
    assert trained["counters"]["epoch"] == 1 and trained["config"]["seed"] == 3
    assert trained["config"]["algorithm"] == "td3" and trained["config"]["episodes_per_epoch"] == 2
    result = lever_flow(None, "train", "--resume", "--checkpoint", str(path))  # finished: nothing more
    assert result.returncode == 0 and f"{path} is at epoch 1 of 1 already: nothing to train" in result.stdout
    assert read_checkpoint(path)["counters"] == trained["counters"]
    result = lever_flow(None, "train", "--resume", "--checkpoint", str(path), "--seed", "1", "--epochs", "2")
    said = unboxed(result.stderr)
    assert result.returncode == 2, result.stderr
    assert f"{path}: seed=1: the agent was trained with seed=3; training on may change only epochs" in said
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("where", ["missing-directory", "a-directory"])
def test_a_checkpoint_path_that_cannot_be_written_is_refused_before_training(tmp_path, where):
    checkpoint = tmp_path / "runs" / "agent.pt" if where == "missing-directory" else tmp_path
    result = lever_flow(None, "train", "--checkpoint", str(checkpoint), "--epochs", "1")
    said = unboxed(result.stderr)
    problem = (
        f"its directory {tmp_path / 'runs'} does not exist"
        if where == "missing-directory"
        else "is a directory"
    )
    assert result.returncode == 2 and f"{checkpoint}: {problem}" in said, result.stderr
    assert "epoch" not in result.stdout and "Traceback" not in result.stderr


def as_in_a_terminal() -> None:
    """The child's Ctrl-C and SIGHUP as in a terminal, also when the suite runs in the background or under
    nohup (which start them ignored, and a command keeps a signal it was started ignoring)."""
    for number in (signal.SIGINT, signal.SIGHUP):
        signal.signal(number, signal.SIG_DFL)


STOPS = [  # what stops a command: Ctrl-C, `timeout`/systemd/`docker stop`, a closed terminal; exit code
    (signal.SIGINT, 130, "interrupted"),
    (signal.SIGTERM, 143, "stopped by SIGTERM"),
    (signal.SIGHUP, 129, "stopped by SIGHUP"),
]


@pytest.mark.parametrize(("stop", "code", "said"), STOPS, ids=["ctrl-c", "sigterm", "sighup"])
def test_a_stopped_train_says_which_epoch_the_checkpoint_holds_and_how_to_finish(tmp_path, stop, code, said):
    from lever_flow.agent.checkpoint import read_checkpoint

    path = tmp_path / "agent.pt"
    train = subprocess.Popen(
        [str(BIN / "lever-flow"), "train", "--epochs", "3", "--checkpoint", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=as_in_a_terminal,
    )
    deadline = time.monotonic() + 120
    while not path.exists() and time.monotonic() < deadline and train.poll() is None:
        time.sleep(0.2)
    train.send_signal(stop)  # in the second epoch
    out, err = train.communicate(timeout=60)
    assert train.returncode == code and "Traceback" not in err, err
    assert f"{said}: {path} holds epoch 1 of 3; `lever-flow train --resume --checkpoint {path}`" in err
    assert read_checkpoint(path)["counters"]["epoch"] == 1


def test_a_learning_rate_that_is_not_positive_is_one_clear_line():
    result = lever_flow(None, "train", "--lr", "-3", "--epochs", "1")
    assert result.returncode == 2
    assert "lr_actor=-3.0 must be positive" in result.stderr and "Traceback" not in result.stderr


def test_train_help_lists_its_options():
    result = lever_flow(None, "train", "--help")
    assert result.returncode == 0
    for option in ("--epochs", "--algorithm", "--resume", "--backend", "--lr"):
        assert option in result.stdout


ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "workflows" / "smoke.yaml"


def one_error_line(result) -> str:
    """The one line a refused command says; it must say nothing else."""
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    return lines[0]


NOT_A_STORE = "error: tracking URI {uri!r} is not an MLflow store or server: use sqlite:///mlflow.db"
FILE_STORE = "error: tracking URI {uri!r} is a path: MLflow's file store is deprecated"


@pytest.mark.parametrize(
    ("args", "uri", "message"),
    [
        (("runs",), "bogus://x", NOT_A_STORE),
        (("run", SMOKE), "bogus://x", NOT_A_STORE),
        (("sweep", SMOKE), "bogus://x", NOT_A_STORE),
        (("stage", "explain", "--run-id", "abc"), "bogus://x", NOT_A_STORE),
        (("view", "abc"), "bogus://x", NOT_A_STORE),
        (("ui",), "bogus://x", NOT_A_STORE),
        (("runs",), "notaurl", FILE_STORE),
        (("run", SMOKE), "file:///tmp/mlruns", FILE_STORE),
    ],
    ids=lambda value: str(value).split("/")[-1] if isinstance(value, Path) else None,
)
def test_a_tracking_uri_that_is_no_store_or_server_is_one_line(tmp_path, args, uri, message):
    said = one_error_line(lever_flow(tmp_path, *args, "--tracking-uri", uri))
    assert said.startswith(message.format(uri=uri)), said
    assert not list(tmp_path.iterdir())


def test_a_tracking_uri_from_the_environment_is_checked_and_named(tmp_path):
    said = one_error_line(lever_flow(tmp_path, "runs", env={"MLFLOW_TRACKING_URI": "bogus://x"}))
    assert said.startswith("error: $MLFLOW_TRACKING_URI 'bogus://x' is not an MLflow store or server"), said


@pytest.mark.parametrize(
    "args",
    [
        ("runs",),
        ("runs", "--tracking-uri", "sqlite:///{tmp}/typo/m.db"),
        ("view", "abc"),
        ("stage", "explain", "--run-id", "abc"),
        ("run", SMOKE, "--resume", "abc"),
    ],
    ids=["runs", "runs-typo", "view", "stage", "run-resume"],
)
def test_a_command_that_reads_a_missing_store_says_so_and_creates_none(tmp_path, args):
    args = [str(arg).format(tmp=tmp_path) for arg in args]
    uri = args[-1] if args[-1].startswith("sqlite") else f"sqlite:///mlflow.db in {tmp_path}"
    said = one_error_line(lever_flow(tmp_path, *args))
    assert said == f"error: there is no MLflow store at {uri}; `lever-flow run` creates one", said
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("train", "--seed", "-1", "--epochs", "1"), "Invalid value for '--seed'"),
        (("oracle", "--episodes", "2", "--seed", "-5"), "Invalid value for '--seed'"),
        (("ui", "--port", "-1"), "Invalid value for '--port'"),
        (("ui", "--port", "99999"), "Invalid value for '--port'"),
        (("ui", "--workers", "0"), "Invalid value for '--workers'"),
        (("emulate", "--rad-per-count", "0"), "error: --rad-per-count: rad_per_count=0.0 must be finite"),
        (("emulate", "--adc-zero", "nan"), "error: --adc-zero: adc_zero=nan is not a reading (0..1023)"),
    ],
    ids=lambda value: "-".join(value[:2]) if isinstance(value, tuple) else None,
)
def test_an_option_out_of_range_is_refused_before_anything_starts(tmp_path, args, message):
    (tmp_path / "mlflow.db").touch()  # ui: a store to serve, were the option good
    result = lever_flow(tmp_path, *args)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert message in unboxed(result.stderr) and result.stdout == "", result.stdout + result.stderr


def test_ui_on_a_port_in_use_says_so_in_one_line(tmp_path):
    import socket

    (tmp_path / "mlflow.db").touch()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        # it binds a real port, as a server would: in a process of its own
        said = one_error_line(lever_flow_process(tmp_path, "ui", "--port", port, timeout=300))
    assert said.startswith(f"error: --port {port}: cannot serve on 127.0.0.1:{port} (Address already in use)")


def test_a_resumed_run_refuses_parameters_other_than_those_it_ran_with(smoke):
    cwd, run_id, _ = smoke  # conftest.py: a smoke run, pretrain seed 3
    said = one_error_line(lever_flow(cwd, "run", SMOKE, "--resume", run_id, "-S", "pretrain.agent.seed=5"))
    assert said == (
        f"error: pretrain.agent.seed=5, but workflow run {run_id} ran with pretrain.agent.seed=3: a resumed "
        "run keeps its parameters (drop the override or edit, or start a new run without --resume)"
    )
    same = lever_flow(cwd, "run", SMOKE, "--resume", run_id, "-S", "pretrain.agent.seed=3")
    assert same.returncode == 0 and same.stdout.splitlines()[-1] == f"workflow run {run_id}", same.stderr


def test_a_stage_rerun_refuses_overrides_of_the_stages_it_keeps(smoke):
    cwd, run_id, _ = smoke  # conftest.py: a smoke run, pretrain seed 3
    said = one_error_line(
        lever_flow(cwd, "stage", "explain", "--run-id", run_id, "-S", "pretrain.agent.seed=5")
    )
    assert said == (
        f"error: pretrain.agent.seed=5: stage 'pretrain' does not run again (only 'explain' does) and keeps "
        f"workflow run {run_id}'s pretrain.agent.seed=3; override only explain.*"
    )


def test_view_refuses_an_episode_of_an_explain_stage(smoke):
    cwd, run_id, _ = smoke  # conftest.py: a smoke run, pretrain seed 3
    said = one_error_line(
        lever_flow(cwd, "view", run_id, "--stage", "explain", "--episode", "5", "--no-viewer")
    )
    assert said.startswith("error: --episode 5: an explain stage shows the episode it explained (episodes/")


# a pretrain of seconds, then a fine-tune long enough to be interrupted
TWO_TRAINS = (
    PRETRAIN
    + """\
  finetune:
    kind: train
    needs: [pretrain]
    params:
      agent: {epochs: 20, episodes_per_epoch: 2, updates_per_cycle: 2, test_episodes: 1, batch_size: 16}
      eval_episodes: 2
      task: {horizon: 10}
"""
)


@pytest.mark.parametrize(("stop", "code", "said"), STOPS, ids=["ctrl-c", "sigterm", "sighup"])
def test_a_stopped_run_marks_the_stage_killed_and_says_how_to_continue(tmp_path, new_store, stop, code, said):
    from mlflow.tracking import MlflowClient

    new_store(tmp_path)
    scratch = tmp_path / "tmp"  # the run's temporary folders (checkpoints, downloads) go here
    scratch.mkdir()
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")} | {"TMPDIR": str(scratch)}
    workflow_file = tiny(tmp_path, TWO_TRAINS)
    workflow = subprocess.Popen(
        [str(BIN / "lever-flow"), "run", workflow_file, "-S", "pretrain.agent.seed=2"],
        cwd=tmp_path,
        env=clean,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=as_in_a_terminal,
    )
    for line in workflow.stdout:  # pretrain done, finetune started
        if line.startswith("finetune: running"):
            break
    workflow.send_signal(stop)
    out, err = workflow.communicate(timeout=60)
    assert workflow.returncode == code and "Traceback" not in err, err
    assert [str(p.relative_to(scratch)) for p in scratch.rglob("*")] == []
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    (parent,) = c.search_runs(["1"], "tags.`lever_flow.workflow` = 'tiny'")
    run_id = parent.info.run_id
    stages = {
        r.data.tags["lever_flow.stage"]: r.info.status
        for r in c.search_runs(["1"], "tags.`lever_flow.stage` != ''")
    }
    assert (parent.info.status, stages) == ("KILLED", {"pretrain": "FINISHED", "finetune": "KILLED"})
    resume = f"lever-flow run {workflow_file} -S pretrain.agent.seed=2 --resume {run_id}"
    assert err.strip().splitlines()[-1] == (  # after MLflow's and training's progress
        f"{said}: workflow run {run_id} (stage finetune, marked KILLED); `{resume}` keeps its finished "
        "stages and runs the rest"
    )
    if stop != signal.SIGINT:  # what stopped the run does not change how it resumes: checked once
        return
    resumed = lever_flow(tmp_path, *resume.split()[1:])  # what it says it does
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert resumed.stdout.startswith("pretrain: finished earlier in this workflow run")
    assert c.get_run(run_id).info.status == "FINISHED"


def start_two_trains(tmp_path: Path, text: str = TWO_TRAINS) -> tuple[subprocess.Popen, str, str, str]:
    """``lever-flow run`` of TWO_TRAINS in the background, once its finetune stage runs: the process, the
    workflow file, the workflow run's id and the finetune stage's."""
    from mlflow.tracking import MlflowClient

    clean = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    workflow_file = tiny(tmp_path, text)
    workflow = subprocess.Popen(
        [str(BIN / "lever-flow"), "run", workflow_file],
        cwd=tmp_path,
        env=clean,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    for line in workflow.stdout:
        if line.startswith("finetune: running"):  # finetune: running (train, run <id>)
            finetune = line.split("run ")[-1].rstrip(")\n")
            break
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    (parent,) = c.search_runs(["1"], "tags.`lever_flow.workflow` = 'tiny'")
    return workflow, workflow_file, parent.info.run_id, finetune


def test_a_killed_run_is_marked_killed_by_the_next_look_and_resumes(tmp_path, new_store):
    from mlflow.tracking import MlflowClient

    new_store(tmp_path)
    workflow, workflow_file, run_id, finetune = start_two_trains(tmp_path)
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    deadline = time.monotonic() + 120
    while not c.get_metric_history(finetune, "train/success_rate") and time.monotonic() < deadline:
        time.sleep(0.2)  # until its first epoch has ended, with its checkpoint
    time.sleep(0.5)
    workflow.kill()  # kill -9: nothing in the process can mark its runs
    workflow.wait()
    epochs_done = len(c.get_metric_history(finetune, "train/success_rate"))
    assert c.get_run(run_id).info.status == "RUNNING"
    listing = lever_flow(tmp_path, "runs")
    assert listing.returncode == 0, listing.stderr
    assert f"{run_id}  tiny  KILLED" in listing.stdout
    assert (
        f"its process ended without ending the run (killed, or the machine stopped) (pid {workflow.pid}"
        in (listing.stdout)
    )
    stages = {
        r.data.tags["lever_flow.stage"]: r.info.status
        for r in c.search_runs(["1"], "tags.`lever_flow.stage` != ''")
    }
    assert stages == {"pretrain": "FINISHED", "finetune": "KILLED"}
    resumed = lever_flow(tmp_path, "run", workflow_file, "--resume", run_id)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert resumed.stdout.startswith("pretrain: finished earlier in this workflow run")
    assert c.get_run(run_id).info.status == "FINISHED"
    # the finetune stage went on from the last epoch the killed run saved, not from epoch 0
    finished = "tags.`lever_flow.stage` = 'finetune' and attributes.status = 'FINISHED'"
    (again,) = c.search_runs(["1"], finished)
    assert again.data.tags["lever_flow.resumed_from"] == finetune
    steps = [m.step for m in c.get_metric_history(again.info.run_id, "train/success_rate")]
    assert steps[0] >= epochs_done and steps[-1] == 20, (steps, epochs_done)


def test_resume_refuses_a_workflow_run_that_is_still_running(tmp_path, new_store):
    new_store(tmp_path)
    # a finetune that outlasts the second command's start on a busy machine (it is killed at the end)
    workflow, workflow_file, run_id, _ = start_two_trains(
        tmp_path, TWO_TRAINS.replace("epochs: 20", "epochs: 5000")
    )
    try:
        second = lever_flow(tmp_path, "run", workflow_file, "--resume", run_id)
    finally:
        workflow.kill()
        workflow.wait()
    lines = [line for line in second.stderr.splitlines() if line.strip()]
    assert second.returncode == 2 and len(lines) == 1, second.stderr
    assert f"workflow run {run_id} is still running (pid {workflow.pid} on host " in lines[0]


def test_a_failed_run_names_the_workflow_run_and_how_to_resume_it(tmp_path, new_store):
    new_store(tmp_path)
    no_arm = ("-S", "deploy.emulate=false")  # and its serial port is not there
    workflow_file = tiny(tmp_path)
    result = lever_flow(tmp_path, "run", workflow_file, *no_arm)
    said = result.stderr.strip().splitlines()[-1]  # after MLflow's and training's progress
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    run_id = said.split("(workflow run ")[-1].split(";")[0]
    resume = f"lever-flow run {workflow_file} {' '.join(no_arm)} --resume {run_id}"
    assert said.startswith("error: deploy: servo bus (U2D2): no serial port /dev/ttyNOTHERE"), said
    assert said.endswith(f" (workflow run {run_id}; `{resume}` keeps its finished stages and runs the rest)")
    resumed = lever_flow(tmp_path, *resume.split()[1:])  # what it says it does: deploy fails again, alone
    assert resumed.returncode == 2 and resumed.stderr.strip().splitlines()[-1] == said, resumed.stderr
    kept = [line.split(":")[0] for line in resumed.stdout.splitlines() if "finished earlier" in line]
    assert kept == ["pretrain"], resumed.stdout


@pytest.mark.parametrize(
    ("command", "defaults"),
    [
        ("train", ["(default: 50, the paper's;", "(default: 0).", "(default: ddpg).", "(default: 1e-3)."]),
        ("emulate", ["upright (default: the hardware config's).", "count (default: the hardware config's)."]),
        ("view", ["(default: the last with recordings).", "(default: 0; an explain stage"]),
    ],
)
def test_help_shows_the_defaults_that_options_without_one_name(command, defaults):
    result = lever_flow(None, command, "--help", env={"COLUMNS": "200"})  # one line per option
    assert result.returncode == 0, result.stderr
    assert all(default in result.stdout for default in defaults), result.stdout
    assert " .  " not in result.stdout  # what rich leaves of a help text's own "[default: ...]"


def test_oracle_over_one_episode_says_episode():
    result = lever_flow(None, "oracle", "--episodes", "1")
    assert result.returncode == 0, result.stderr
    assert " over 1 episode (threshold" in result.stdout.splitlines()[-1], result.stdout


def test_oracle_gui_without_a_display_says_it_needs_one(tmp_path):
    # in a process of its own: were the check gone, pybullet's GUI would end the process it runs in
    no_display = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run(
        [str(BIN / "lever-flow"), "oracle", "--gui"], capture_output=True, text=True, env=no_display
    )
    assert (
        one_error_line(result) == "error: --gui needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    )


def test_view_keeps_recordings_in_a_cache_not_a_new_temporary_directory_each_time(smoke, tmp_path):
    cwd, run_id, _ = smoke  # conftest.py: a smoke run, pretrain seed 3
    cache = tmp_path / "cache"
    for _ in range(2):  # the second view reuses the first's place
        result = lever_flow(cwd, "view", run_id, "--no-viewer", env={"XDG_CACHE_HOME": str(cache)})
        assert result.returncode == 0, result.stderr
        (path,) = (Path(line) for line in result.stdout.splitlines())
        assert path.is_file() and path.is_relative_to(cache / "lever-flow" / "recordings"), path
    assert len(list(cache.rglob("*.rrd"))) == 1


RACE = """\
name: race
stages:
  demos:
    kind: demonstrate
    params: {demonstrations: {episodes: 1}, task: {horizon: 5}}
"""


def test_runs_started_at_once_in_a_new_folder_all_finish(tmp_path):
    # each creates the store and the experiment if it is not there yet: at once, both exist for them all
    (tmp_path / "race.yaml").write_text(RACE)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    started = [
        subprocess.Popen(
            [str(BIN / "lever-flow"), "run", "race.yaml", "-S", f"demos.seed={seed}"],
            cwd=tmp_path,
            env=clean,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in range(4)
    ]
    errors = [process.communicate(timeout=300)[1] for process in started]
    assert [process.returncode for process in started] == [0] * 4, "\n".join(e[-1500:] for e in errors)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory, new_store) -> Path:
    """A folder whose store holds one run of the tiny workflow: pretrain, then deploy on the emulator."""
    cwd = tmp_path_factory.mktemp("tiny")
    new_store(cwd)
    first = lever_flow(cwd, "run", tiny(cwd))
    assert first.returncode == 0, first.stderr[-2000:]
    return cwd


def test_a_damaged_upstream_policy_is_one_line_naming_the_run(tiny_store):
    from mlflow.tracking import MlflowClient

    from lever_flow.workflow import artefacts

    c = MlflowClient(tracking_uri=f"sqlite:///{tiny_store / 'mlflow.db'}")
    (pretrain,) = c.search_runs(["1"], "tags.`lever_flow.stage` = 'pretrain'")
    (model,) = c.search_logged_models(["1"], filter_string=f"source_run_id = '{pretrain.info.run_id}'")
    stored = Path(model.artifact_location.removeprefix("file://")) / artefacts.POLICY_IN_MODEL
    policy = stored.read_bytes()
    stored.write_bytes(b"not a checkpoint")  # a damaged disk, or a file planted in a shared store
    try:
        again = lever_flow(
            tiny_store, "stage", "deploy", "--run-id", pretrain.data.tags["mlflow.parentRunId"]
        )
    finally:
        stored.write_bytes(policy)  # the store's other tests deploy it
    said = [line for line in again.stderr.splitlines() if line.startswith(("error", "Traceback"))]
    assert again.returncode == 2 and len(said) == 1, again.stderr[-2000:]
    assert f"the policy of train run {pretrain.info.run_id}: " in said[0], said
    assert "not a lever-flow checkpoint" in said[0]


def test_a_killed_commands_scratch_folder_is_removed_by_the_next_command(tmp_path, monkeypatch):
    import tempfile

    from lever_flow import stopping

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = tmp_path / "lever-flow-999999999-abcd"  # no such PID: its command was killed (kill -9)
    alive = tmp_path / f"lever-flow-{os.getpid()}-efgh"  # a command still running
    for folder in (dead, alive):
        (folder / "tmpcheckpoint").mkdir(parents=True)
    with stopping.scratch_directory() as scratch:
        assert Path(scratch).parent == tmp_path
    assert not dead.exists() and alive.exists() and not Path(scratch).exists()


def test_deploy_runs_a_registered_policy_on_the_emulator_outside_any_workflow(tiny_store):
    from mlflow.tracking import MlflowClient

    cwd = tiny_store
    c = MlflowClient(tracking_uri=f"sqlite:///{cwd / 'mlflow.db'}")
    runs_before = {r.info.run_id for e in c.search_experiments() for r in c.search_runs([e.experiment_id])}
    deployed_alias = "models:/lever-flow-policy@deployed"  # set by the workflow's deploy
    bad = lever_flow(cwd, "deploy", deployed_alias, "-S", "deploy.hardware.max_step=-1")
    assert "lever-flow deploy -S deploy.hardware.max_step=-1: " in one_error_line(bad)
    unknown = one_error_line(lever_flow(cwd, "deploy", "models:/lever-flow-policy@nope"))
    assert unknown.startswith("error: models:/lever-flow-policy@nope: ")
    runs_after = {r.info.run_id for e in c.search_experiments() for r in c.search_runs([e.experiment_id])}
    assert runs_after == runs_before  # refused before any run started

    # one short episode: the paper's five take a minute
    one_episode = ("-S", "deploy.task.horizon=5", "-S", "deploy.episodes=[{start: home, lever_angle: 0.5}]")
    deployed = lever_flow(cwd, "deploy", deployed_alias, *one_episode)
    assert deployed.returncode == 0, deployed.stderr[-2000:]
    run = c.get_run(deployed.stdout.strip().splitlines()[-1].split()[-1])
    assert run.info.status == "FINISHED" and c.get_experiment(run.info.experiment_id).name == "deploys"
    assert run.data.tags["lever_flow.policy_version"] == "lever-flow-policy/1"  # the pretrain stage's
    assert "deploy/success_rate" in run.data.metrics
    assert "episodes/episodes.json" in [a.path for a in c.list_artifacts(run.info.run_id, "episodes")]
    assert c.get_model_version("lever-flow-policy", "1").tags["deploy_run"] == run.info.run_id
    listed = lever_flow(cwd, "runs").stdout.splitlines()  # newest first: the deploy, then the workflow run
    assert listed[0].startswith(
        f"{run.info.run_id}  deploy models:/lever-flow-policy@deployed (lever-flow-policy/1)  FINISHED  "
    )
    assert listed[1].startswith("    deploy       FINISHED  deploy/success_rate ")
