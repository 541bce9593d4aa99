"""What lever-flow does when things go wrong: every fault of issue #23 against a scratch store and the
emulator, as a user's shell meets it (the ``lever-flow`` console script in a subprocess).

    python benchmarks/faults.py [--only NAME,NAME] [--stops N] [--keep DIR]

Each case runs in a folder of its own (its default store, and TMPDIR inside it). One table row a case: what
happened (the last line the command said), its exit code, the runs it left RUNNING in the store, the servos'
torque after it (from the emulator's log: every servo that went on went off, or '-' where nothing ran on
the arm), and what it left behind (files in its TMPDIR, partial checkpoints). Target: every row safe,
0 RUNNING, torque off, nothing left, no traceback and no hang. A final JSON line holds the rows.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import pickle
import random
import resource
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from mlflow.tracking import MlflowClient

from lever_flow.workflow import artefacts

ROOT = Path(__file__).resolve().parent.parent
LEVER_FLOW = str(Path(sys.executable).parent / "lever-flow")
# a pretrain of a few seconds, a deploy of one short episode on the emulator
PRETRAIN = """\
name: faults
stages:
  pretrain:
    kind: train
    params:
      agent: {epochs: 30, episodes_per_epoch: 2, updates_per_cycle: 2, test_episodes: 1, batch_size: 16}
      eval_episodes: 2
      task: {horizon: 10}
"""
DEPLOY = """\
  deploy:
    kind: deploy
    needs: [pretrain]
    params:
      episodes: [{start: home, lever_angle: 0.5, goal: -0.3}, {start: home, lever_angle: -0.5, goal: 0.3}]
      task: {horizon: 60}
"""
QUICK = PRETRAIN.replace("epochs: 30", "epochs: 1")
EXPLAIN = """\
  explain:
    kind: explain
    needs: [deploy]
    params:
      second_estimator: {max_evals: 50, background_samples: 4}
"""
FINETUNE = """\
  finetune:
    kind: train
    needs: [pretrain]
    params:
      agent: {epochs: 200, episodes_per_epoch: 2, updates_per_cycle: 2, test_episodes: 1, batch_size: 16}
      eval_episodes: 2
      task: {horizon: 10}
"""
RANDOM_STOPS = 20  # stops of the stops-anywhere case
STOP_WINDOW_S = 3.0  # they land uniformly in the stage's first seconds: downloads, simulator, store writes


@dataclass
class Row:
    case: str
    happened: str
    exit_code: int | None
    running: int
    torque: str
    left: str
    clean: bool = True  # ended on its own, without a traceback

    @property
    def safe(self) -> bool:
        # a servo that no longer answers cannot be turned off from here: safe when the line says so
        torque_safe = self.torque in ("-", "off") or self.torque.endswith("told")
        return self.running == 0 and torque_safe and self.left == "-" and self.clean


class Scratch:
    """One case's folder: the workflow file, its store, its TMPDIR."""

    def __init__(self, root: Path, name: str, workflow: str = PRETRAIN):
        self.dir = root / name
        (self.dir / "tmp").mkdir(parents=True)
        self.workflow = self.dir / "workflow.yaml"
        self.workflow.write_text(workflow)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
        self.env["TMPDIR"] = str(self.dir / "tmp")

    def start(self, *args: str) -> subprocess.Popen:
        return subprocess.Popen(  # Ctrl-C and SIGHUP as a terminal has them, also when this runs under nohup
            [LEVER_FLOW, *args],
            preexec_fn=lambda: [signal.signal(n, signal.SIG_DFL) for n in (signal.SIGINT, signal.SIGHUP)],
            cwd=self.dir,
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def run(
        self, *args: str, timeout: float = 600, wrapper: tuple[str, ...] = (), preexec_fn=None
    ) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*wrapper, LEVER_FLOW, *args],
            cwd=self.dir,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            preexec_fn=preexec_fn,
        )

    def client(self) -> MlflowClient:
        return MlflowClient(tracking_uri=f"sqlite:///{self.dir / 'mlflow.db'}")

    def runs(self) -> list:
        if not (self.dir / "mlflow.db").exists():
            return []
        c = self.client()
        return [r for e in c.search_experiments() for r in c.search_runs([e.experiment_id])]

    def running(self) -> int:
        return sum(r.info.status == "RUNNING" for r in self.runs())

    def left(self) -> str:
        """Files in its TMPDIR (a command's own scratch folder is removed however it ends) and partial
        checkpoints anywhere in the folder."""
        left = [p for p in (self.dir / "tmp").rglob("*")]
        left += [p for p in self.dir.rglob(".*.partial")]
        return ", ".join(str(p.relative_to(self.dir)) for p in left[:3]) or "-"

    def torque(self) -> str:
        """'off' when every servo the emulator turned on was turned off again (its log on the deploy runs)."""
        logs = []
        c = self.client() if (self.dir / "mlflow.db").exists() else None
        for run in self.runs():
            if run.data.tags.get("lever_flow.kind") == "deploy":
                try:
                    path = c.download_artifacts(run.info.run_id, "emulator.log", str(self.dir / "downloads"))
                except Exception:  # no log: the emulator never started
                    continue
                logs.append(Path(path).read_text().splitlines())
        if not logs:
            return "-"
        for said in logs:
            for servo in (11, 12, 13, 14, 15):
                changes = [line for line in said if line in (f"torque {servo} on", f"torque {servo} off")]
                if changes and changes[-1].endswith(" on"):
                    return f"ON ({servo})"
        return "off"


def last_line(text: str) -> str:
    # what follows a progress bar's last segment on its line, and no bar or download line itself
    said_lines = [line.rsplit("]", 1)[-1] if "%|" in line else line for line in text.splitlines()]
    lines = [line for line in said_lines if line.strip() and "it/s" not in line]
    said = lines[-1] if lines else ""
    return said if len(said) <= 90 else said[:87] + "..."


def row(case: str, scratch: Scratch, result_code: int | None, said: str) -> Row:
    return Row(case, said, result_code, scratch.running(), scratch.torque(), scratch.left())


def deploy_row(case: str, scratch: Scratch, result_code: int | None, stderr: str) -> Row:
    """``row`` of a deploy that met a fault: torque left on is "told" when the command's line names the
    servo and says to switch the power off (a servo that no longer answers cannot be turned off)."""
    said = row(case, scratch, result_code, last_line(stderr))
    if said.torque.startswith("ON") and "switch the arm's power off" in stderr:
        said.torque += " told"
    return said


def wait_for(process: subprocess.Popen, prefix: str, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    for line in process.stdout:
        if line.startswith(prefix) or time.monotonic() > deadline:
            return


# --- the cases -------------------------------------------------------------------------------------


def stopped_by(root: Path, number: int, stage: str) -> Row:
    name = signal.Signals(number).name
    workflow = PRETRAIN + DEPLOY if stage == "deploy" else PRETRAIN
    scratch = Scratch(root, f"{name.lower()}-{stage}", workflow)
    process = scratch.start("run", str(scratch.workflow))
    wait_for(process, f"{stage}: running")
    time.sleep(3.0 if stage == "deploy" else 1.0)  # inside the deploy's first episode, or training
    process.send_signal(number)
    _, err = process.communicate(timeout=120)
    return row(f"{name} during {stage}", scratch, process.returncode, last_line(err))


def stops_anywhere(root: Path, stops: int = RANDOM_STOPS) -> Row:
    """``stops`` stops (SIGTERM, Ctrl-C, SIGHUP in turn) at random moments of a fine-tune's first
    seconds, beside a busy process as in a loaded CI: a stop can land in any library's middle. Each must
    end the command within a minute, with its exit code, without a traceback, leaving nothing RUNNING."""
    signals = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    hung, tracebacks, codes, running, left, slowest = 0, 0, set(), 0, [], 0.0
    try:
        for attempt in range(stops):
            number = signals[attempt % len(signals)]
            scratch = Scratch(root, f"stop-{attempt}", QUICK + FINETUNE)
            process = scratch.start("run", str(scratch.workflow))
            wait_for(process, "finetune: running")
            time.sleep(random.uniform(0.0, STOP_WINDOW_S))
            process.send_signal(number)
            sent = time.monotonic()
            try:
                _, err = process.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                hung += 1
                process.kill()
                _, err = process.communicate()
            slowest = max(slowest, time.monotonic() - sent)
            tracebacks += "Traceback" in err
            # killed by the signal itself (-N: it landed in the interpreter's teardown) is 128 + N to a shell
            codes.add(128 - process.returncode if process.returncode < 0 else process.returncode)
            running += scratch.running()
            left_behind = scratch.left()
            left += [] if left_behind == "-" else [left_behind]
    finally:
        busy.kill()
        busy.wait()
    said = f"{hung} hung, {tracebacks} tracebacks, exit codes {sorted(codes)}, slowest exit {slowest:.1f} s"
    return Row(
        f"{stops} stops at random moments",
        said,
        max(codes),
        running,
        "-",
        ", ".join(left[:2]) or "-",
        clean=hung == 0 and tracebacks == 0 and codes <= {128 + n for n in signals},
    )


def killed(root: Path) -> Row:
    scratch = Scratch(root, "kill-9")
    process = scratch.start("run", str(scratch.workflow))
    wait_for(process, "pretrain: running")
    time.sleep(1.0)
    process.kill()
    process.wait()
    before = scratch.running()
    marked = "KILLED" if "KILLED" in scratch.run("runs").stdout else "?"
    return row(
        "kill -9 during train, then `runs`",
        scratch,
        process.returncode,
        f"{before} RUNNING after the kill; then `runs` says {marked}",
    )


def refused(root: Path, case: str, workflow: str, *args: str) -> Row:
    scratch = Scratch(root, case.split(":")[0].replace(" ", "-").replace("/", "_"), workflow)  # one folder
    start = time.monotonic()
    result = scratch.run("run", str(scratch.workflow), *args, timeout=120)
    seconds = time.monotonic() - start
    return row(case, scratch, result.returncode, f"{last_line(result.stderr)} ({seconds:.1f} s)")


def planted_checkpoint(root: Path) -> Row:
    scratch = Scratch(root, "planted", QUICK + DEPLOY)
    first = scratch.run("run", str(scratch.workflow))
    if first.returncode != 0:
        return row("planted policy", scratch, first.returncode, last_line(first.stderr))
    (pretrain,) = [r for r in scratch.runs() if r.data.tags.get("lever_flow.stage") == "pretrain"]
    marker = scratch.dir / "code-ran"

    class Payload:  # what unpickling with weights_only=False would run
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    # what the deploy loads: the policy file of the train run's logged policy model
    (model,) = scratch.client().search_logged_models(
        [pretrain.info.experiment_id], filter_string=f"source_run_id = '{pretrain.info.run_id}'"
    )
    stored = Path(model.artifact_location.removeprefix("file://")) / artefacts.POLICY_IN_MODEL
    stored.write_bytes(pickle.dumps({"config": Payload()}))
    again = scratch.run("stage", "deploy", "--run-id", pretrain.data.tags["mlflow.parentRunId"])
    ran = "its code RAN" if marker.exists() else "its code did not run"
    return row(
        "planted policy (pickle with code)",
        scratch,
        again.returncode,
        f"{ran}: {last_line(again.stderr)}",
    )


def at_once(root: Path) -> Row:
    scratch = Scratch(root, "at-once", QUICK)
    started = [
        scratch.start("run", str(scratch.workflow), "-S", f"pretrain.agent.seed={s}") for s in range(4)
    ]
    codes = [p.wait(timeout=600) for p in started]
    return row("4 runs at once in a new folder", scratch, max(codes), f"exit codes {codes}")


def files_limited() -> None:
    """The kernel's limit on file size (RLIMIT_FSIZE), 3 MB: writes past it fail as on a full disk, and
    the store's database still fits."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead of killing
    resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))


def disk_full(root: Path) -> Row:
    scratch = Scratch(root, "disk-full", QUICK)
    result = scratch.run("run", str(scratch.workflow), preexec_fn=files_limited)
    return row("a full disk (files capped at 3 MB)", scratch, result.returncode, last_line(result.stderr))


# the artefact store (./mlruns) mounted read-only over itself, in a mount namespace of the command's own
READ_ONLY_STORE = (
    "unshare",
    "--mount",
    "sh",
    "-c",
    'mount --bind mlruns mlruns && mount -o remount,bind,ro mlruns && exec "$0" "$@"',
)


def store_read_only(root: Path) -> Row:
    scratch = Scratch(root, "read-only-store", QUICK)
    (scratch.dir / "mlruns").mkdir()
    result = scratch.run("run", str(scratch.workflow), wrapper=READ_ONLY_STORE)
    if "mount" in result.stderr and not scratch.runs():  # unshare or mount refused: not root
        return row("read-only artefact store", scratch, None, "not measured: mounting needs root")
    return row("read-only artefact store", scratch, result.returncode, last_line(result.stderr))


def emulator_fault(root: Path, fault: str) -> Row:
    """A deploy on an emulator that injects ``fault`` (``deploy.emulator_faults``) a second in."""
    scratch = Scratch(root, "fault-" + fault.replace(":", "-").replace("@", "-at-"), QUICK + DEPLOY)
    result = scratch.run("run", str(scratch.workflow), "-S", f"deploy.emulator_faults=[{fault}]")
    return deploy_row(f"emulator fault {fault}", scratch, result.returncode, result.stderr)


def port_vanishes(root: Path) -> Row:
    """The deploy's emulator killed mid-episode: both its ports vanish under the deploy (EIO), as when the
    arm's USB cable is pulled."""
    scratch = Scratch(root, "port-vanishes", QUICK + DEPLOY)
    process = scratch.start("run", str(scratch.workflow))
    wait_for(process, "deploy: running")
    time.sleep(3.0)  # inside the first episode
    emulators = subprocess.run(
        ["pgrep", "-f", "cli emulate"], capture_output=True, text=True
    ).stdout.split()  # this case's: the others have ended
    for pid in emulators:
        os.kill(int(pid), signal.SIGKILL)
    _, err = process.communicate(timeout=120)
    return deploy_row("the arm's ports vanish mid-episode", scratch, process.returncode, err)


# --- issue #35: records a later command cannot rewrite, stores that move, resume, tampering, the database


def stage_stopped_on_finished(root: Path, stage: str) -> Row:
    """``stage STAGE --run-id`` on a FINISHED workflow run, stopped by SIGTERM: the workflow run's record
    must stay as it was."""
    scratch = Scratch(root, f"stage-{stage}-stopped", QUICK + DEPLOY + EXPLAIN)
    first = scratch.run("run", str(scratch.workflow))
    run_id = first.stdout.strip().splitlines()[-1].split()[-1]
    before = scratch.client().get_run(run_id)
    process = scratch.start("stage", stage, "--run-id", run_id)
    wait_for(process, f"{stage}: running")
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    after = scratch.client().get_run(run_id)
    kept = after.info.status == before.info.status and after.data.tags == before.data.tags
    said = f"workflow run {before.info.status} -> {after.info.status}: {last_line(err)}"
    return Row(f"SIGTERM of `stage {stage}` on a FINISHED run", said, process.returncode, scratch.running(),
               scratch.torque(), scratch.left(), clean=kept and "Traceback" not in err)  # fmt: skip


def copied_store(root: Path) -> Row:
    """A project folder copied with ``cp -r``, run in the copy: refused until relocated, then it writes
    only inside itself."""
    original = Scratch(root, "store-original", QUICK)
    original.run("run", str(original.workflow))
    scratch = Scratch(root, "store-copy", QUICK)
    subprocess.run(["cp", "-r", f"{original.dir}/.", str(scratch.dir)], check=True)
    before = sorted(p for p in (original.dir / "mlruns").rglob("*"))
    refused_line = last_line(scratch.run("run", str(scratch.workflow), "-S", "pretrain.agent.seed=1").stderr)
    scratch.run("relocate")
    ran = scratch.run("run", str(scratch.workflow), "-S", "pretrain.agent.seed=1")
    untouched = sorted(p for p in (original.dir / "mlruns").rglob("*")) == before
    said = f"{refused_line[:50]}...; relocated, ran: the original {'untouched' if untouched else 'WRITTEN'}"
    return Row("a store copied with cp -r, run in the copy", said, ran.returncode, scratch.running(),
               "-", scratch.left(), clean=untouched and "Traceback" not in ran.stderr)  # fmt: skip


def sweep_resumed(root: Path) -> Row:
    """A sweep stopped by Ctrl-C, one of its runs resumed twice at once: one goes ahead and finishes."""
    scratch = Scratch(root, "sweep-resumed", PRETRAIN.replace("epochs: 30", "epochs: 3"))
    process = scratch.start("sweep", str(scratch.workflow), "--seeds", "2")
    wait_for(process, "[2/2]")
    wait_for(process, "    pretrain: running")
    process.send_signal(signal.SIGINT)
    process.communicate(timeout=120)
    (killed,) = [r for r in scratch.runs() if r.data.tags.get("lever_flow.seed") == "1"]
    resumes = [scratch.start("run", str(scratch.workflow), "--resume", killed.info.run_id) for _ in range(2)]
    ends = [p.communicate(timeout=600) for p in resumes]
    codes = sorted(p.returncode for p in resumes)
    status = scratch.client().get_run(killed.info.run_id).info.status
    said = f"two resumes at once: exit codes {codes}, the run {status}"
    return Row("a stopped sweep's run resumed, twice at once", said, max(codes), scratch.running(), "-",
               scratch.left(), clean=codes == [0, 2] and status == "FINISHED"
               and not any("Traceback" in err for _, err in ends))  # fmt: skip


TAMPERINGS = (
    "empty config",
    "three sizes",
    "string hidden_sizes",
    "negative sizes",
    "wide layers",
    "symlink",
)


def tampered_policy(root: Path, change: str) -> Row:
    """A registered policy's file changed in the store, then ``lever-flow deploy`` of it."""
    import torch

    scratch = Scratch(root, "tampered-" + change.replace(" ", "-"), QUICK)
    scratch.run("run", str(scratch.workflow))
    (pretrain,) = [r for r in scratch.runs() if r.data.tags.get("lever_flow.stage") == "pretrain"]
    (model,) = scratch.client().search_logged_models(
        [pretrain.info.experiment_id], filter_string=f"source_run_id = '{pretrain.info.run_id}'"
    )
    stored = Path(model.artifact_location.removeprefix("file://")) / artefacts.POLICY_IN_MODEL
    if change == "symlink":
        stored.unlink()
        stored.symlink_to("/etc/passwd")
    else:
        state = torch.load(stored, weights_only=True)
        state = {**state, "config": dict(state["config"])}
        if change == "empty config":
            state["config"] = {}
        elif change == "three sizes":
            state["sizes"] = list(state["sizes"])[:3]
        elif change == "string hidden_sizes":
            state["config"]["hidden_sizes"] = "256"
        elif change == "negative sizes":
            state["sizes"] = [-19, 1, 4, 100]
        elif change == "wide layers":
            state["config"]["hidden_sizes"] = [30_000, 30_000]
        torch.save(state, stored)
    result = scratch.run("deploy", "models:/lever-flow-policy/1")
    return row(f"tampered policy: {change}", scratch, result.returncode, last_line(result.stderr))


def database_broken(root: Path, how: str) -> Row:
    """The tracking database read-only (chattr +i: root writes through permissions) or on a full disk."""
    scratch = Scratch(root, f"database-{how}", QUICK)
    scratch.run("run", str(scratch.workflow))
    if how == "read-only":
        db = scratch.dir / "mlflow.db"
        subprocess.run(["chattr", "+i", str(db)], check=True)
        try:
            result = scratch.run("run", str(scratch.workflow), "-S", "pretrain.agent.seed=1")
        finally:
            subprocess.run(["chattr", "-i", str(db)], check=True)
        return row("read-only tracking database", scratch, result.returncode, last_line(result.stderr))
    full = (  # the store's folder on a small disk of the command's own, filled
        "unshare", "--mount", "sh", "-c",
        "mkdir -p disk && mount -t tmpfs -o size=64m tmpfs disk "
        "&& cp -r mlflow.db mlruns workflow.yaml disk/ "
        '&& cd disk && "$0" relocate > /dev/null && (dd if=/dev/zero of=filler bs=64k 2> /dev/null; true) '
        '&& "$0" "$@"; code=$?; cp mlflow.db ../after.db; exit $code',
    )  # fmt: skip
    result = scratch.run("run", "workflow.yaml", "-S", "pretrain.agent.seed=1", wrapper=full)
    import sqlite3

    with sqlite3.connect(scratch.dir / "after.db") as after:
        running = after.execute("SELECT count(*) FROM runs WHERE status = 'RUNNING'").fetchone()[0]
    said = last_line(result.stderr)
    clean = "Traceback" not in result.stderr
    return Row("a full disk under the tracking database", said, result.returncode, running, "-", "-", clean)


def deploy_killed(root: Path) -> Row:
    """``kill -9`` of a deploy on the emulator, then ``lever-flow runs``: its scratch folder goes too."""
    scratch = Scratch(root, "kill-9-deploy", QUICK)
    scratch.run("run", str(scratch.workflow))
    process = scratch.start("deploy", "models:/lever-flow-policy/1", "-S", "deploy.task.horizon=200")
    deadline = time.monotonic() + 120
    while not list((scratch.dir / "tmp").glob("lever-flow-*/lever-flow-*")) and time.monotonic() < deadline:
        time.sleep(0.2)  # the emulator is up
    time.sleep(2.0)
    process.kill()
    process.wait()
    left_after_kill = len(list((scratch.dir / "tmp").glob("lever-flow-*")))
    scratch.run("runs")
    return row("kill -9 during a deploy, then `runs`", scratch, process.returncode,
               f"{left_after_kill} scratch folder after the kill; then `runs` removes it")  # fmt: skip


def bomb() -> str:
    text = "a: &a [x, x, x, x, x, x, x, x, x]\n"
    for before, name in zip("abcdefgh", "bcdefghi"):
        text += f"{name}: &{name} [{', '.join([f'*{before}'] * 9)}]\n"
    return text + QUICK


CASES = {
    "sigterm-train": lambda root: stopped_by(root, signal.SIGTERM, "pretrain"),
    "sighup-train": lambda root: stopped_by(root, signal.SIGHUP, "pretrain"),
    "sigterm-deploy": lambda root: stopped_by(root, signal.SIGTERM, "deploy"),
    "stops-anywhere": stops_anywhere,
    "kill-9": killed,
    "planted": planted_checkpoint,
    "at-once": at_once,
    "disk-full": disk_full,
    "read-only-store": store_read_only,
    "lever-silent": lambda root: emulator_fault(root, "lever-silent@1"),
    "lever-rail": lambda root: emulator_fault(root, "lever-rail@1"),
    "servo-error": lambda root: emulator_fault(root, "servo-error:12@1"),
    "servo-silent": lambda root: emulator_fault(root, "servo-silent:13@1"),
    "port-vanishes": port_vanishes,
    "max-step": lambda root: refused(
        root, "max_step=-1", QUICK + DEPLOY, "--dry-run", "-S", "deploy.hardware.max_step=-1"
    ),
    "nan": lambda root: refused(
        root, "lr_actor=nan", QUICK, "--dry-run", "-S", "pretrain.agent.lr_actor=.nan"
    ),
    "counts": lambda root: refused(
        root, "eval_episodes=1e9", QUICK, "--dry-run", "-S", "pretrain.eval_episodes=1000000000"
    ),
    "alias-bomb": lambda root: refused(root, "alias bomb", bomb(), "--dry-run"),
    "deep": lambda root: refused(
        root,
        "deep nesting",
        QUICK.replace("eval_episodes: 2", "eval_episodes: " + "[" * 5000 + "]" * 5000),
        "--dry-run",
    ),
    "stage-name": lambda root: refused(
        root, "stage name pre'train", QUICK.replace("  pretrain:", "  pre'train:"), "--dry-run"
    ),
    "stage-explain-stopped": lambda root: stage_stopped_on_finished(root, "explain"),
    "stage-deploy-stopped": lambda root: stage_stopped_on_finished(root, "deploy"),
    "copied-store": copied_store,
    "sweep-resumed": sweep_resumed,
    **{
        f"tampered-{change.replace(' ', '-')}": functools.partial(tampered_policy, change=change)
        for change in TAMPERINGS
    },
    "max-evals": lambda root: refused(
        root,
        "max_evals=1e9",
        QUICK + DEPLOY + EXPLAIN,
        "--dry-run",
        "-S",
        "explain.second_estimator.max_evals=1000000000",
    ),  # fmt: skip
    "explain-threads": lambda root: refused(
        root,
        "explain.torch_threads=100000",
        QUICK + DEPLOY + EXPLAIN,
        "--dry-run",
        "-S",
        "explain.torch_threads=100000",
    ),  # fmt: skip
    "read-only-database": lambda root: database_broken(root, "read-only"),
    "full-database": lambda root: database_broken(root, "full"),
    "name-path": lambda root: refused(
        root, "workflow name ../../x", QUICK.replace("name: faults", "name: ../../x")
    ),
    "name-reserved": lambda root: refused(
        root, "workflow name deploys", QUICK.replace("name: faults", "name: deploys")
    ),
    "kill-9-deploy": deploy_killed,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", type=lambda text: text.split(","), default=list(CASES))
    parser.add_argument("--stops", type=int, default=RANDOM_STOPS, help="stops of the stops-anywhere case")
    parser.add_argument("--keep", type=Path, help="keep the cases' folders here (default: a temporary one)")
    args = parser.parse_args()
    unknown = [name for name in args.only if name not in CASES]
    if unknown:
        parser.error(f"unknown case {unknown[0]!r}; cases: {', '.join(CASES)}")
    root = args.keep or Path(tempfile.mkdtemp(prefix="lever-flow-faults-"))
    cases = CASES | {"stops-anywhere": lambda root: stops_anywhere(root, args.stops)}
    rows = []
    for name in args.only:
        start = time.monotonic()
        rows.append(cases[name](root))
        print(f"{name}: {time.monotonic() - start:.0f} s", file=sys.stderr, flush=True)
    width = max(len(r.case) for r in rows)
    print(f"\n{'case':<{width}} {'exit':>4} {'RUNNING':>7} {'torque':>12} {'left':<6} what happened")
    for r in rows:
        print(f"{r.case:<{width}} {r.exit_code!s:>4} {r.running:>7} {r.torque:>12} {r.left:<6} {r.happened}")
    safe = sum(r.safe for r in rows)
    print(f"{safe} of {len(rows)} cases safe (0 RUNNING, torque off, nothing left behind); folders in {root}")
    print(
        json.dumps(
            {"benchmark": "faults", "safe": safe, "cases": len(rows), "rows": [asdict(r) for r in rows]}
        )
    )


if __name__ == "__main__":
    main()
