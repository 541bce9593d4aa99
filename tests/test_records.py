"""What a store keeps: a later command never rewrites a finished record, a copied store writes only inside
itself, and a stopped sweep's run resumes to the end. The CLI in this process, and in processes of its own
where they are stopped, killed or run at once; checked in the store."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import lever_flow
from mlflow.tracking import MlflowClient
from tiny import DEPLOY_STAGE, PRETRAIN_STAGE

BIN = Path(sys.executable).parent
TWO_EPISODES = "[{start: home, lever_angle: 0.5, goal: -0.3}, {start: home, lever_angle: -0.4, goal: 0.4}]"
# seconds of training, then a deploy and an explain long enough to be stopped once they print "running"
WORKFLOW = (
    "name: records\nstages:\n"
    + PRETRAIN_STAGE
    + DEPLOY_STAGE.replace("[{start: home, lever_angle: 0.5, goal: -0.3}]", TWO_EPISODES)
    + """\
  explain:
    kind: explain
    needs: [deploy]
    params:
      second_estimator: {max_evals: 50, background_samples: 4}
"""
)


def as_in_a_terminal() -> None:
    """Ctrl-C and SIGHUP as in a terminal, also when the suite runs in the background (SIGINT ignored)."""
    for number in (signal.SIGINT, signal.SIGHUP):
        signal.signal(number, signal.SIG_DFL)


def environment() -> dict[str, str]:
    """The store in the command's folder; its lines as it prints them (stopped when it says "running")."""
    return {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")} | {"PYTHONUNBUFFERED": "1"}


def start(cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "lever-flow"), *args], cwd=cwd, env=environment(), text=True, preexec_fn=as_in_a_terminal,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip


def stop_once(
    process: subprocess.Popen, said: str, stop: int, after: str = "", wait: float = 0.0
) -> tuple[str, str]:
    """Send ``stop`` ``wait`` s after the command prints a line starting with ``said`` (after one starting
    with ``after``); what it printed then."""
    for wanted in (after, said) if after else (said,):
        for line in process.stdout:
            if line.startswith(wanted):
                break
    time.sleep(wait)
    process.send_signal(stop)
    out, err = process.communicate(timeout=120)
    return out, err


def store(cwd: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{cwd / 'mlflow.db'}")


def every_run(cwd: Path) -> list:
    return store(cwd).search_runs([e.experiment_id for e in store(cwd).search_experiments()])


@pytest.fixture(scope="module")
def finished(tmp_path_factory, new_store) -> tuple[Path, str]:
    """A finished workflow run of WORKFLOW in a store of its own: the folder and the run's id."""
    cwd = tmp_path_factory.mktemp("records")
    new_store(cwd)
    (cwd / "records.yaml").write_text(WORKFLOW)
    result = lever_flow(cwd, "run", "records.yaml")
    assert result.returncode == 0, result.stderr[-2000:]
    return cwd, result.stdout.strip().splitlines()[-1].split()[-1]


STOPS = [(signal.SIGTERM, 143), (signal.SIGINT, 130)]


@pytest.mark.parametrize("stage", ["explain", "deploy"])
@pytest.mark.parametrize(("stop", "code"), STOPS, ids=["sigterm", "ctrl-c"])
def test_a_stage_run_again_and_stopped_is_killed_alone_and_leaves_its_finished_workflow_as_it_was(
    finished, stage, stop, code
):
    cwd, run_id = finished
    before = store(cwd).get_run(run_id)
    command = start(cwd, "stage", stage, "--run-id", run_id)
    out, err = stop_once(command, f"{stage}: running", stop)
    assert command.returncode == code and "Traceback" not in err, err[-2000:]
    after = store(cwd).get_run(run_id)
    assert after.info.status == "FINISHED" and after.info.end_time == before.info.end_time
    assert after.data.tags == before.data.tags  # no error, no new owner
    added = max(  # the stage run this command added
        (r for r in every_run(cwd) if r.data.tags.get("mlflow.parentRunId") == run_id),
        key=lambda r: r.info.start_time,
    )
    assert (added.info.run_name, added.info.status) == (stage, "KILLED")
    assert f"stage {stage} marked KILLED (workflow run {run_id} left as it was)" in err.splitlines()[-1]


def test_a_copied_store_is_refused_until_relocated_then_writes_and_reads_only_inside_itself(
    finished, tmp_path
):
    run_id = finished[1]
    original = moved_copy(finished[0], tmp_path / "original")  # a store of the test's own, to delete
    copy = tmp_path / "copy"
    shutil.copytree(original, copy)
    refused = lever_flow(copy, "runs")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert refused.stderr.strip() == (
        f"error: the store {copy / 'mlflow.db'} records its artefacts in {original / 'mlruns'}, not beside "
        f"it in {copy / 'mlruns'}: it was copied or moved; `lever-flow relocate` points it at its own"
    )
    relocated = lever_flow(copy, "relocate")
    assert relocated.returncode == 0 and f"to {copy / 'mlruns'}" in relocated.stdout, relocated.stderr
    shutil.rmtree(original / "mlruns")  # what the copy still read or wrote there would now fail
    again = lever_flow(copy, "stage", "explain", "--run-id", run_id)
    assert again.returncode == 0, again.stderr[-2000:]
    deployed = lever_flow(copy, "deploy", "models:/lever-flow-policy/1", "-S", "deploy.task.horizon=3")
    assert deployed.returncode == 0, deployed.stderr[-2000:]
    assert not (original / "mlruns").exists()
    c = store(copy)
    read = 0
    for run in every_run(copy):  # every artefact of every run, the original's and the copy's, reads back
        assert run.info.artifact_uri.startswith(str(copy / "mlruns")), run.info.artifact_uri
        for path in walk(c, run.info.run_id):
            assert Path(c.download_artifacts(run.info.run_id, path, str(tmp_path / "read"))).is_file()
            read += 1
    assert read > 20
    import mlflow  # the registered policy too, through the Model Registry's own record of where it is

    mlflow.set_tracking_uri(f"sqlite:///{copy / 'mlflow.db'}")
    try:
        model = mlflow.artifacts.download_artifacts(
            "models:/lever-flow-policy/1", dst_path=str(tmp_path / "m")
        )
    finally:
        mlflow.set_tracking_uri(None)
    assert (Path(model) / "extra_files" / "policy.pt").is_file()


def moved_copy(store_folder: Path, to: Path) -> Path:
    """A copy of a store's folder at ``to``, relocated there."""
    shutil.copytree(store_folder, to)
    assert lever_flow(to, "relocate").returncode == 0
    return to


def test_a_policy_file_that_points_outside_its_store_is_refused_naming_the_file_and_why(finished, tmp_path):
    store_folder = moved_copy(finished[0], tmp_path / "store")
    (planted,) = (store_folder / "mlruns").glob("records/models/*/artifacts/extra_files/policy.pt")
    planted.unlink()
    planted.symlink_to("/etc/passwd")
    refused = lever_flow(store_folder, "deploy", "models:/lever-flow-policy/1")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr[-2000:]
    assert refused.stderr.strip().splitlines()[-1] == (
        "error: models:/lever-flow-policy/1: extra_files/policy.pt: Invalid path: resolved path is outside "
        "the artifact directory"
    )


def walk(c: MlflowClient, run_id: str, folder: str | None = None) -> list[str]:
    files = []
    for item in c.list_artifacts(run_id, folder):
        files.extend(walk(c, run_id, item.path) if item.is_dir else [item.path])
    return files


SWEPT = "name: records\nstages:\n" + PRETRAIN_STAGE.replace("epochs: 1,", "epochs: 30,")


def test_a_sweep_stopped_by_ctrl_c_resumes_one_of_its_runs_to_finished_with_its_own_parameters(
    tmp_path, new_store
):
    new_store(tmp_path)
    (tmp_path / "records.yaml").write_text(SWEPT)
    sweep = start(tmp_path, "sweep", "records.yaml", "--seeds", "2", "-S", "pretrain.eval_episodes=1")
    out, err = stop_once(sweep, "    pretrain: running", signal.SIGINT, after="[2/2]", wait=2.0)  # seed 1's
    assert sweep.returncode == 130 and "Traceback" not in err, err[-2000:]
    (killed,) = [r for r in every_run(tmp_path) if r.data.tags.get("lever_flow.seed") == "1"]
    assert killed.info.status == "KILLED"
    resume = ("run", "records.yaml", "--resume", killed.info.run_id)
    refused = lever_flow(tmp_path, *resume, "-S", "pretrain.agent.epochs=2")  # the run keeps its own
    assert refused.returncode == 2 and "a resumed run keeps its parameters" in refused.stderr, refused.stderr
    two = [start(tmp_path, *resume), start(tmp_path, *resume)]  # both at once, each its own: one goes ahead
    results = [two[0].communicate(timeout=600), two[1].communicate(timeout=600)]
    codes = [process.returncode for process in two]
    assert sorted(codes) == [0, 2], [err[-1500:] for _, err in results]
    won, lost = results[codes.index(0)], results[codes.index(2)][1]
    assert "Traceback" not in lost and (
        "is being resumed by another command" in lost or "is still running" in lost
    ), lost
    assert (  # its seed and the grid's eval_episodes=1, without passing them again
        f"resuming workflow run {killed.info.run_id} with the parameters it recorded: "
        "records.yaml says pretrain.agent.seed=0 and 1 more, the run keeps "
        "pretrain.agent.seed=1"
    ) in won[0], won[0]
    resumed = store(tmp_path).get_run(killed.info.run_id)
    assert resumed.info.status == "FINISHED" and "lever_flow.error" not in resumed.data.tags
    stages = [r for r in every_run(tmp_path) if r.data.tags.get("mlflow.parentRunId") == killed.info.run_id]
    (again,) = [r for r in stages if r.info.status == "FINISHED"]
    params = again.data.params
    assert (params["pretrain.agent.seed"], params["pretrain.eval_episodes"]) == ("1", "1")


def test_a_read_only_tracking_database_is_one_line_naming_it_and_what_to_do(finished, tmp_path):
    store_folder = moved_copy(finished[0], tmp_path / "store")
    (store_folder / "records.yaml").write_text(WORKFLOW)
    db = store_folder / "mlflow.db"
    if subprocess.run(["chattr", "+i", str(db)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not supported here: no way to make the database read-only for root")
    try:
        refused = lever_flow(store_folder, "run", "records.yaml", "-S", "pretrain.agent.seed=5")
    finally:
        subprocess.run(["chattr", "-i", str(db)], check=True)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr[-2000:]
    assert refused.stderr.strip() == (
        f"error: the tracking database {db} cannot be written: it is read-only: make it and its folder "
        "writable, or use another store"
    )


FULL_DISK = """\
mount -t tmpfs -o size=64m tmpfs "$1" || exit 99
cp -r "$2"/. "$1"/ && cd "$1" && "$3" relocate > /dev/null
dd if=/dev/zero of=filler bs=64k 2> /dev/null
"$3" run records.yaml -S pretrain.agent.seed=5
code=$?
cp mlflow.db "$2"/after.db
exit $code
"""


def test_a_full_disk_under_the_tracking_database_is_one_line_and_leaves_no_run_running(finished, tmp_path):
    source, mount = tmp_path / "store", tmp_path / "disk"
    moved_copy(finished[0], source)
    (source / "records.yaml").write_text(WORKFLOW)
    mount.mkdir()
    script = tmp_path / "full.sh"
    script.write_text(FULL_DISK)
    full = subprocess.run(  # in a mount namespace of its own: the small disk goes with the command
        ["unshare", "-m", "sh", str(script), str(mount), str(source), str(BIN / "lever-flow")],
        capture_output=True, text=True, timeout=600, env=environment(),
    )  # fmt: skip
    if full.returncode == 99 or "unshare: " in full.stderr:
        pytest.skip("no mount namespace here for a small disk")
    assert full.returncode == 2 and "Traceback" not in full.stderr, full.stderr[-2000:]
    assert full.stderr.strip().splitlines()[-1] == (
        f"error: the tracking database {mount / 'mlflow.db'} cannot be written: its disk is full: free space "
        "there, or use another store"
    )
    import sqlite3

    with sqlite3.connect(source / "after.db") as after:
        assert after.execute("SELECT count(*) FROM runs WHERE status = 'RUNNING'").fetchone() == (0,)


def test_a_deploy_killed_outright_leaves_its_scratch_folder_to_the_next_command_which_removes_it(
    finished, tmp_path
):
    cwd = finished[0]
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = environment() | {"TMPDIR": str(scratch)}
    deploy = subprocess.Popen(
        [str(BIN / "lever-flow"), "deploy", "models:/lever-flow-policy/1", "-S", "deploy.task.horizon=200"],
        cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(scratch.glob("lever-flow-*/lever-flow-*")) and time.monotonic() < deadline:
        time.sleep(0.2)  # until the emulator it started is up (its own scratch folder inside the deploy's)
    assert [p.name.split("-")[2] for p in scratch.glob("lever-flow-*")] == [str(deploy.pid)]
    time.sleep(2)  # the arm moves
    deploy.kill()  # kill -9: nothing in the process can clean up
    deploy.wait(timeout=30)
    assert list(scratch.glob("lever-flow-*"))  # left behind...
    listed = lever_flow(cwd, "runs", env={"TMPDIR": str(scratch)}, timeout=120)
    assert listed.returncode == 0, listed.stderr[-2000:]
    assert list(scratch.glob("lever-flow-*")) == []  # ...until the next command, as its runs are
