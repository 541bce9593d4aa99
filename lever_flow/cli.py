"""The ``lever-flow`` command line."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from envs import BACKENDS
from envs.reality import PROFILES
from lever_flow import stopping


class Commands(TyperGroup):
    """The commands, with a tracking store that cannot be used, or a database that cannot be written, as
    one line (any command that opens the store can meet one)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except Exception as error:
            from lever_flow.tracking import TrackingError, database_failure  # MLflow: once something failed

            if isinstance(error, TrackingError):
                _fail(str(error))
            failure = database_failure(error)
            if failure is None:
                raise
            _fail(failure)


app = typer.Typer(
    cls=Commands,
    help="lever-flow: the lever study (DDPG + HER, PyBullet -> MuJoCo -> real arm, SHAP) as a tracked "
    "experiment.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


class Start(StrEnum):
    home = "home"
    grasp = "grasp"


Backend = StrEnum("Backend", {name: name for name in BACKENDS})  # the simulators envs/ offers
RANDOMIZING = tuple(name for name, backend in BACKENDS.items() if backend.randomizes)
RANDOMIZING_ONLY = f"({', '.join(RANDOMIZING)} only)"  # for --randomize's help


@app.callback()
def main() -> None:
    """Run `lever-flow COMMAND --help` for a command's options."""


@app.command()
def oracle(
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to run.")] = 10,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the first episode; episode i uses seed + i.")] = 0,
    start: Annotated[
        Start, typer.Option(help="Start each episode from home or grasping the lever.")
    ] = Start.home,
    backend: Annotated[Backend, typer.Option(help="Simulator to run in.")] = Backend.pybullet,
    randomize: Annotated[
        bool, typer.Option(help=f"Randomise the lever and servo dynamics per episode {RANDOMIZING_ONLY}.")
    ] = False,
    gui: Annotated[bool, typer.Option(help="Show the simulator's window (needs a display).")] = False,
) -> None:
    """Roll out the scripted oracle and print each episode's final lever-angle error."""

    from envs import env_class
    from envs.oracle import OracleController, rollout
    from envs.randomization import DynamicsRandomization
    from envs.task import TaskConfig

    _check_randomization(backend, randomize)
    if gui and not _has_display():  # else a silent exit 1
        _fail("--gui needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set)")
    config = TaskConfig(randomization=DynamicsRandomization(enabled=randomize))
    env = env_class(backend.value)(config, render_mode="human" if gui else None)
    controller = OracleController(env.config)
    threshold = env.config.success_threshold
    typer.echo(f"{'episode':>7} {'seed':>5} {'start':>7} {'goal':>7} {'error':>7}  result")
    successes = 0
    try:
        for i in range(episodes):
            error, success = rollout(env, controller, seed=seed + i, options={"start": start.value})
            successes += success
            episode = env.episode
            typer.echo(
                f"{i:>7} {seed + i:>5} {episode.lever_angle:>+7.3f} {episode.goal:>+7.3f} {error:>7.4f}  "
                f"{'success' if success else 'miss'}"
            )
    finally:
        env.close()
    typer.echo(
        f"success rate {successes / episodes:.2f} over {episodes} episode{'s' if episodes > 1 else ''} "
        f"(threshold {threshold} rad)"
    )


class Algorithm(StrEnum):
    ddpg = "ddpg"
    td3 = "td3"


@app.command()
def train(
    backend: Annotated[Backend, typer.Option(help="Simulator to train in.")] = Backend.pybullet,
    epochs: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Epochs of 30 episodes in all (default: 50, the paper's; with --resume, the checkpoint's).",
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option(min=0, help="Seed of networks, exploration and episodes (default: 0).")
    ] = None,
    algorithm: Annotated[
        Algorithm | None, typer.Option(help="DDPG as in the paper, or TD3 (default: ddpg).")
    ] = None,
    lr: Annotated[float | None, typer.Option(help="Actor and critic learning rate (default: 1e-3).")] = None,
    randomize: Annotated[bool, typer.Option(help=f"Dynamics randomisation {RANDOMIZING_ONLY}.")] = False,
    checkpoint: Annotated[
        str, typer.Option(help="Where to write the checkpoint after every epoch.")
    ] = "agent.pt",
    resume: Annotated[
        bool,
        typer.Option(
            help="Train --checkpoint on to --epochs in all, exactly as it was trained so far (its seed, "
            "algorithm and learning rates; pass its --backend)."
        ),
    ] = False,
) -> None:
    """Train DDPG + HER on the lever task, printing each epoch's test success rate."""
    import functools

    from envs import env_class
    from envs.randomization import DynamicsRandomization
    from envs.task import TaskConfig

    _check_randomization(backend, randomize)
    _check_checkpoint_target(checkpoint)
    chosen = {
        "seed": seed,
        "algorithm": algorithm.value if algorithm else None,
        "lr_actor": lr,
        "lr_critic": lr,
    }
    chosen = {name: value for name, value in chosen.items() if value is not None}
    config = None if resume else _training_config(chosen, epochs)
    task = TaskConfig(randomization=DynamicsRandomization(enabled=randomize))
    make_env = functools.partial(env_class(backend.value), task)
    # the agent imports torch and TorchRL (seconds): only once the options are known to be good
    from lever_flow.agent.checkpoint import save_checkpoint
    from lever_flow.agent.loop import train as run_training

    agent = None
    if resume:
        agent, config = _resumed_agent(checkpoint, make_env, chosen, epochs)
        if agent.epoch >= config.epochs:
            typer.echo(
                f"{checkpoint} is at epoch {agent.epoch} of {config.epochs} already: nothing to train "
                "(a larger --epochs trains it on)"
            )
            return
        typer.echo(f"resuming {checkpoint} at epoch {agent.epoch} of {config.epochs}")
    saved_epoch = agent.epoch if agent is not None else None  # what the checkpoint holds

    def report(metrics, agent):
        nonlocal saved_epoch
        save_checkpoint(agent, checkpoint, include_replay=True)  # with the buffer, --resume continues exactly
        saved_epoch = metrics.epoch
        typer.echo(
            f"epoch {metrics.epoch:>3}  success {metrics.success_rate:.2f}  "
            f"critic {metrics.critic_loss:.4f}  q {metrics.q_mean:+.2f}  "
            f"{metrics.env_steps_per_s:.0f} steps/s  {metrics.updates_per_s:.0f} updates/s"
        )

    try:
        result = run_training(make_env, config, agent=agent, on_epoch=report)
    except KeyboardInterrupt:
        _training_stopped(checkpoint, saved_epoch, config.epochs, backend, randomize)
    typer.echo(f"final test success {result.success_rate:.2f}; checkpoint {checkpoint}")


TRAIN_OPTIONS = {"seed": "--seed", "algorithm": "--algorithm", "lr_actor": "--lr", "lr_critic": "--lr"}


def _check_checkpoint_target(checkpoint: str) -> None:
    """A --checkpoint that can be written, found now rather than when the first epoch is saved."""
    target = Path(checkpoint)
    if target.is_dir() or not target.parent.is_dir():
        problem = "is a directory" if target.is_dir() else f"its directory {target.parent} does not exist"
        raise typer.BadParameter(f"{checkpoint}: {problem}", param_hint="--checkpoint")


def _training_config(chosen: dict, epochs: int | None):
    """The agent's settings of a new training run: the paper's, with the options given."""
    from lever_flow.agent.config import AgentConfig

    try:
        return AgentConfig(**chosen, **({"epochs": epochs} if epochs else {}))
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--lr") from None


def _resumed_agent(checkpoint: str, make_env, chosen: dict, epochs: int | None):
    """(the agent of --checkpoint, the settings it trains on with): it goes on as it was trained, the rule
    train() holds it to, checked here first to name the option."""
    import contextlib
    import dataclasses

    from lever_flow.agent.checkpoint import CheckpointError, check_resumable, load_agent

    try:
        with contextlib.closing(make_env()) as env:
            agent = load_agent(checkpoint, env)
    except CheckpointError as error:
        raise typer.BadParameter(str(error), param_hint="--checkpoint") from None
    config = dataclasses.replace(agent.config, **chosen, epochs=epochs or agent.config.epochs)
    try:
        check_resumable(agent.config, config)
    except ValueError as error:
        changed = next(TRAIN_OPTIONS[name] for name in chosen if chosen[name] != getattr(agent.config, name))
        raise typer.BadParameter(f"{checkpoint}: {error}", param_hint=changed) from None
    return agent, config


def _training_stopped(
    checkpoint: str, saved_epoch: int | None, epochs: int, backend, randomize: bool
) -> None:
    """Ctrl-C or a stop signal in ``train``: what the checkpoint holds and how to finish; exits."""
    if saved_epoch is None:
        typer.echo(f"{stopping.name()} before the first epoch ended: no checkpoint written", err=True)
    else:
        same_simulator = (f" --backend {backend.value}" if backend is not Backend.pybullet else "") + (
            " --randomize" if randomize else ""
        )
        typer.echo(
            f"{stopping.name()}: {checkpoint} holds epoch {saved_epoch} of {epochs}; "
            f"`lever-flow train --resume --checkpoint {checkpoint}{same_simulator}` finishes the run",
            err=True,
        )
    raise typer.Exit(stopping.exit_code()) from None


# the --tracking-uri of the commands that start runs
DefaultTrackingUri = Annotated[
    str | None,
    typer.Option(help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db)."),
]


def _check_randomization(backend: Backend, randomize: bool) -> None:
    if randomize and backend.value not in RANDOMIZING:  # said short: Typer's box is 80 columns wide
        needed = " or ".join(RANDOMIZING)
        raise typer.BadParameter(f"dynamics randomisation needs --backend {needed}", param_hint="--randomize")


def _fail(message: str) -> None:
    """Bad input: one line on stderr, exit code 2, no traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _command(*args: str, overrides: list[str] | None, tracking_uri: str | None) -> str:
    """``lever-flow ARGS`` with this command's ``-S`` overrides and tracking URI, quoted for a shell."""
    line = ["lever-flow", *args, *[arg for value in overrides or () for arg in ("-S", value)]]
    return shlex.join(line + (["--tracking-uri", tracking_uri] if tracking_uri else []))


def _has_display() -> bool:
    """Whether a window can open here (X11 or Wayland)."""

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _interrupted(error, then: str) -> None:
    """Ctrl-C in a workflow run: what it stopped, and ``then``, how to go on."""
    if error.workflow_marked:
        stage = f"stage {error.stage}, " if error.stage else ""
        what = f"workflow run {error.run_id} ({stage}marked KILLED)"
    elif error.stage:
        what = f"stage {error.stage} marked KILLED (workflow run {error.run_id} left as it was)"
    else:
        what = f"nothing ran (workflow run {error.run_id} left as it was)"
    typer.echo(f"{stopping.name()}: {what}; {then}", err=True)
    raise typer.Exit(stopping.exit_code())


@app.command()
def run(
    file: Annotated[str, typer.Argument(help="Workflow YAML, e.g. workflows/paper.yaml.")],
    set_: Annotated[
        list[str] | None, typer.Option("--set", "-S", help="Override a parameter: STAGE.key.path=value.")
    ] = None,
    dry_run: Annotated[bool, typer.Option(help="Validate and print the plan; run nothing.")] = False,
    force: Annotated[
        list[str] | None, typer.Option(help="Re-run STAGE even if a cached run matches.")
    ] = None,
    resume: Annotated[
        str | None,
        typer.Option(
            help="Continue workflow run RUN_ID: keep its finished stages, run the rest (same parameters)."
        ),
    ] = None,
    tracking_uri: DefaultTrackingUri = None,
) -> None:
    """Run a workflow; prints the workflow's MLflow run id."""
    from lever_flow.workflow.engine import resumed_workflow, run_workflow
    from lever_flow.workflow.errors import Interrupted, StageFailed, WorkflowError
    from lever_flow.workflow.loader import load_workflow

    def resume_line(run_id: str) -> str:  # the same file and parameters: --resume refuses others
        again = _command("run", file, overrides=set_, tracking_uri=tracking_uri)
        return f"`{again} --resume {run_id}` keeps its finished stages and runs the rest"

    try:
        loaded = load_workflow(file, tuple(set_ or ()))
        if dry_run:
            for name in loaded.workflow.order():
                stage = loaded.workflow.stages[name]
                needs = f" <- {', '.join(stage.needs)}" if stage.needs else ""
                typer.echo(f"{name}: {stage.kind}{needs}")
            return
        if resume is not None:  # the parameters the run recorded: a sweep's seed too, with no re-passing
            loaded = resumed_workflow(loaded, resume, tuple(set_ or ()), tracking_uri, echo=typer.echo)
        run_id = run_workflow(
            loaded, force=tuple(force or ()), tracking_uri=tracking_uri, resume_run_id=resume, echo=typer.echo
        )
    except StageFailed as error:
        _fail(f"{error} (workflow run {error.run_id}; {resume_line(error.run_id)})")
    except WorkflowError as error:
        _fail(str(error))
    except Interrupted as error:
        _interrupted(error, resume_line(error.run_id))
    typer.echo(f"workflow run {run_id}")


class Executor(StrEnum):
    local = "local"
    ray = "ray"


@app.command()
def sweep(
    file: Annotated[str, typer.Argument(help="Workflow YAML, e.g. workflows/smoke.yaml.")],
    seeds: Annotated[int, typer.Option(min=1, help="Seeds 0..N-1 of every grid point.")] = 1,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", "-S", help="A parameter's values: STAGE.key.path=v1,v2 (one value: all runs)."),
    ] = None,
    executor: Annotated[
        Executor, typer.Option(help="Run serially here, or each run as a Ray task.")
    ] = Executor.local,
    ray_address: Annotated[
        str | None, typer.Option(help="A Ray cluster to use (default: start a local Ray on this machine).")
    ] = None,
    cpus_per_run: Annotated[
        int | None,
        typer.Option(
            min=1, help="CPUs (and torch threads) of each run (default: 1 on Ray; local: the file's)."
        ),
    ] = None,
    tracking_uri: DefaultTrackingUri = None,
) -> None:
    """Run a workflow over a grid of parameter values and seeds; prints mean ± std of the headline metrics
    per grid point, and the sweep's MLflow run id."""
    from lever_flow.sweep import format_table, run_sweep
    from lever_flow.workflow.errors import WorkflowError

    if ray_address is not None and executor is not Executor.ray:
        _fail("--ray-address needs --executor ray")
    try:
        result = run_sweep(
            file,
            tuple(set_ or ()),
            seeds=seeds,
            executor=executor.value,
            ray_address=ray_address,
            cpus_per_run=cpus_per_run,
            tracking_uri=tracking_uri,
            echo=typer.echo,
        )
    except WorkflowError as error:
        _fail(str(error))
    except KeyboardInterrupt:
        typer.echo(f"error: {stopping.name()}; the sweep's runs are marked KILLED", err=True)
        raise typer.Exit(stopping.exit_code()) from None
    typer.echo(format_table(result.summary))
    typer.echo(f"sweep run {result.run_id}")
    if result.failed:
        first = result.failed[0]
        more = f" (and {len(result.failed) - 1} more)" if len(result.failed) > 1 else ""
        typer.echo(
            f"error: {len(result.failed)} of {len(result.outcomes)} runs failed: {first.variant.label} "
            f"seed {first.variant.seed}: {first.error}{more}",
            err=True,
        )
        raise typer.Exit(1)


@app.command()
def stage(
    name: Annotated[str, typer.Argument(help="The stage to run, e.g. explain.")],
    run_id: Annotated[str, typer.Option(help="The workflow run whose upstream stages it uses.")],
    set_: Annotated[
        list[str] | None, typer.Option("--set", "-S", help="Override a parameter: STAGE.key.path=value.")
    ] = None,
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
) -> None:
    """Run one stage of an existing workflow run again, on its upstream stages' artefacts."""
    from lever_flow.workflow.engine import run_workflow, workflow_of_run
    from lever_flow.workflow.errors import Interrupted, WorkflowError

    try:
        loaded = workflow_of_run(run_id, tuple(set_ or ()), tracking_uri)
        run_workflow(loaded, tracking_uri=tracking_uri, resume_run_id=run_id, only=name, echo=typer.echo)
    except WorkflowError as error:
        _fail(str(error))
    except Interrupted as error:
        again = _command("stage", name, "--run-id", run_id, overrides=set_, tracking_uri=tracking_uri)
        _interrupted(error, f"`{again}` runs it again")
    typer.echo(f"workflow run {run_id}")


@app.command()
def deploy(
    model_uri: Annotated[
        str,
        typer.Argument(
            help="The policy: models:/lever-flow-policy@champion, models:/NAME/VERSION or "
            "runs:/RUN_ID/policy."
        ),
    ],
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            "-S",
            help="A deploy parameter: deploy.key.path=value, e.g. deploy.emulate=false for the real arm.",
        ),
    ] = None,
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
) -> None:
    """Deploy a policy from the Model Registry (or a run) on the emulator, or on the arm, outside any
    workflow: the paper's five test episodes, logged as a deploy stage logs them."""
    from lever_flow import tracking
    from lever_flow.workflow.errors import WorkflowError
    from lever_flow.workflow.loader import load_stage_params

    try:
        params = load_stage_params("deploy", tuple(set_ or ()), "lever-flow deploy")
    except WorkflowError as error:
        _fail(str(error))
    tracking.configure(tracking_uri, existing=True)
    from lever_flow.workflow.stages.deploy import deploy_model  # torch, MuJoCo: once the input is good

    try:
        run_id, metrics = deploy_model(model_uri, params)
    except WorkflowError as error:
        _fail(str(error))
    except KeyboardInterrupt:
        typer.echo(f"{stopping.name()}: the deploy run is marked KILLED, torque off", err=True)
        raise typer.Exit(stopping.exit_code()) from None
    typer.echo(" ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
    typer.echo(f"deploy run {run_id}")


@app.command()
def measure(
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            "-S",
            help="A deploy parameter: deploy.key.path=value, e.g. deploy.emulate=false for the real arm, "
            "deploy.emulator_reality=worn for another emulated arm.",
        ),
    ] = None,
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
) -> None:
    """Measure the arm a deploy would run on: a state read's round trip and each joint's answer to a small
    step (walked home first, torque off after), fitted to the model; logs both with a plot, and names the
    nearest reality profile (docs/hardware.md says what to do about it)."""
    from lever_flow import tracking
    from lever_flow.workflow.errors import WorkflowError
    from lever_flow.workflow.loader import load_stage_params

    try:
        params = load_stage_params("deploy", tuple(set_ or ()), "lever-flow measure")
    except WorkflowError as error:
        _fail(str(error))
    tracking.configure(tracking_uri)  # an arm is measured before anything has run: a new store is fine
    from lever_flow.measure import measure_arm_run  # MuJoCo: once the input is good

    try:
        report = measure_arm_run(params)
    except WorkflowError as error:
        _fail(str(error))
    except KeyboardInterrupt:
        typer.echo(f"{stopping.name()}: the measure run is marked KILLED, torque off", err=True)
        raise typer.Exit(stopping.exit_code()) from None
    typer.echo(f"latency {report.latency * 1000:.1f} ms (a state read's median round trip)")
    for joint, scale in report.stiffness.items():
        typer.echo(f"{joint} stiffness x{scale:.2f} of the model's")
    typer.echo(f"nearest reality profile: {', '.join(report.nearest)} (docs/hardware.md)")
    typer.echo(f"measure run {report.run_id}")


@app.command()
def relocate(tracking_uri: DefaultTrackingUri = None) -> None:
    """Point a SQLite store that was copied or moved with its folder at the artefacts beside it (its
    records name the folder it came from, and other commands refuse it until then)."""
    from lever_flow import store, tracking

    uri = tracking.configure(tracking_uri, existing=True, moved_ok=True)
    db = store.database(uri)
    if db is None:
        _fail(f"{uri} is not a SQLite store: only a SQLite store's folder holds its artefacts")
    root = store.artefact_root(db)
    if not root.is_dir():
        _fail(f"{db} has no {store.ARTEFACT_FOLDER}/ beside it: copy the store's folder whole, with it")
    roots, rows = store.relocate(db, tracking.OWNER_TAG)
    if not roots:
        typer.echo(f"{db} keeps its artefacts in {root} already: nothing to do")
        return
    typer.echo(f"{db}: {rows} records moved from {', '.join(map(str, roots))} to {root}")


@app.command()
def ui(
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port of the MLflow UI on 127.0.0.1.")] = 5000,
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
    workers: Annotated[
        int,
        typer.Option(
            min=1, help="Server worker processes; one serves one person's browser and starts fastest."
        ),
    ] = 1,
) -> None:
    """Start the MLflow UI on the current store (a tracking server serves its own: open its address)."""
    import socket

    from lever_flow import tracking

    uri = tracking.configure(tracking_uri)
    if tracking.is_server(uri):  # `mlflow ui` cannot serve a store behind a server
        typer.echo(f"{uri} is an MLflow server, which serves its own UI: open {uri} in a browser")
        _echo_runs_links(uri)
        return
    with socket.socket() as probe:  # taken: one line now, not the server's logs and traceback
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as error:
            _fail(f"--port {port}: cannot serve on 127.0.0.1:{port} ({error.strerror}); pick another port")
    mlflow = os.path.join(os.path.dirname(sys.executable), "mlflow")
    typer.echo(f"MLflow UI for {uri} on http://127.0.0.1:{port}")
    _echo_runs_links(f"http://127.0.0.1:{port}")
    # in a process group of its own, which is ended whole however this command ends: the server's workers
    # would otherwise outlive a SIGTERM or SIGHUP
    server = subprocess.Popen(
        [mlflow, "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port)]
        + ["--workers", str(workers)],
        start_new_session=True,
    )
    try:
        code = server.wait()
    except KeyboardInterrupt:
        code = stopping.exit_code()
    finally:
        stop_group(server)
    raise typer.Exit(code)


def _echo_runs_links(ui_url: str) -> None:
    """Where each experiment's runs open in the UI (its plain address opens on MLflow's GenAI pages)."""
    from lever_flow import tracking

    for name, link in tracking.ui_runs_links(ui_url):
        typer.echo(f"  {name}: {link}")


def stop_group(process: subprocess.Popen, timeout: float = 10.0) -> None:
    """End ``process`` and its whole process group: SIGTERM, then SIGKILL what is left after ``timeout`` s."""
    import contextlib
    import signal
    import time

    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        process.poll()  # reaps the leader: then only the living keep its group
        try:
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()


@app.command()
def emulate(
    fault: Annotated[
        list[str] | None,
        typer.Option(
            help="Inject a fault: lever-silent, lever-rail, servo-error:ID or servo-silent:ID, from the "
            "start or @SECONDS after the torque first goes on (e.g. servo-error:13@2). Repeatable."
        ),
    ] = None,
    adc_zero: Annotated[
        float | None,
        typer.Option(help="Lever calibration: the reading at upright (default: the hardware config's)."),
    ] = None,
    rad_per_count: Annotated[
        float | None,
        typer.Option(help="Lever calibration: rad per ADC count (default: the hardware config's)."),
    ] = None,
    late: Annotated[
        float,
        typer.Option(
            help="Answer nothing for SECONDS after opening the ports, then all that queued up (an emulator "
            "on a busy machine).",
            metavar="SECONDS",
        ),
    ] = 0.0,
    exit_with_parent: Annotated[
        bool, typer.Option(help="Stop when the process that started it ends (a deploy's emulator).")
    ] = False,
    reality: Annotated[
        str,
        typer.Option(
            help=f"Emulate another arm than the model: one of {', '.join(PROFILES)} (docs/hardware.md).",
            metavar="PROFILE",
        ),
    ] = "nominal",
) -> None:
    """Emulate the arm's servo bus and lever sensor on two pseudo-terminals, MuJoCo behind them.

    Prints `dynamixel: <path>` and `lever: <path>` first, then torque changes and faults; serves until
    Ctrl-C or SIGTERM.
    """
    import dataclasses
    import signal

    from envs.emulator.server import Emulator, Fault
    from envs.hardware.robot import HardwareConfig
    from envs.reality import profile

    try:
        faults = tuple(Fault.parse(text) for text in fault or ())
    except ValueError as error:
        _fail(f"--fault: {error}")
    try:
        arm = profile(reality)
    except ValueError as error:
        _fail(f"--reality: {error}")

    def say(line: str) -> None:
        typer.echo(line)
        sys.stdout.flush()

    config = HardwareConfig()
    for option, field, value in [
        ("--adc-zero", "adc_zero", adc_zero),
        ("--rad-per-count", "rad_per_count", rad_per_count),
    ]:
        if value is not None:  # one at a time: an error is that option's
            try:
                config = dataclasses.replace(config, **{field: value})
            except ValueError as error:
                _fail(f"{option}: {error}")
    try:
        emulator = Emulator(
            config, faults, log=say, late=late, exit_with_parent=exit_with_parent, reality=arm
        )
    except ValueError as error:
        _fail(f"--late: {error}")
    signal.signal(signal.SIGTERM, lambda *_: emulator.stop())
    try:
        emulator.serve(
            on_ready=lambda: (
                say(f"dynamixel: {emulator.dynamixel_path}"),
                say(f"lever: {emulator.lever_path}"),
            )
        )
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()


@app.command()
def view(
    run_id: Annotated[str, typer.Argument(help="A workflow run, or one stage's run.")],
    stage: Annotated[
        str | None, typer.Option(help="Stage of a workflow run (default: the last with recordings).")
    ] = None,
    episode: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Episode of the stage's reviewed episodes (default: 0; an explain stage shows the one it "
            "explained).",
        ),
    ] = None,
    viewer: Annotated[
        bool, typer.Option(help="Open the Rerun viewer (without a display: only print the file's path).")
    ] = True,
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
) -> None:
    """Open an episode's Rerun recording (3D replay beside its time series) in the Rerun viewer; for an
    explain stage, the explained episode with its SHAP attributions on the same timeline."""

    from lever_flow import tracking
    from lever_flow.workflow.queries import RecordingNotFound, download_recordings, find_recordings

    tracking.configure(tracking_uri, existing=True)
    try:
        recordings = find_recordings(run_id, stage, episode or 0)
    except RecordingNotFound as error:
        _fail(str(error))
    if episode is not None and len(recordings) > 1:  # an explanation: its episode's replay and attributions
        replay_run, replay = recordings[0]
        _fail(
            f"--episode {episode}: an explain stage shows the episode it explained ({replay} of run "
            f"{replay_run}); view its deploy stage for the others"
        )
    # a cache, not temporary directories: the viewer replaces this process, which cannot clean up after it
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lever-flow" / "recordings"
    paths = download_recordings(recordings, cache)
    for path in paths:
        typer.echo(path)
    if viewer and _has_display():
        rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
        os.execv(rerun, [rerun, *paths])


@app.command()
def runs(
    tracking_uri: Annotated[str | None, typer.Option(help="MLflow tracking URI.")] = None,
    limit: Annotated[int, typer.Option(min=1, help="Most recent runs to list.")] = 10,
) -> None:
    """List workflow runs with their stages' status and headline metrics, and deploys outside workflows."""
    import datetime

    from lever_flow import tracking
    from lever_flow.workflow.queries import recent_workflow_runs

    tracking.configure(tracking_uri, existing=True)
    recent = recent_workflow_runs(limit)
    if not recent:  # an empty store, or one with only other tools' runs
        typer.echo("no workflow runs yet")
        return
    for parent in recent:
        when = datetime.datetime.fromtimestamp(parent.start_time_ms / 1000).strftime("%Y-%m-%d %H:%M")
        swept = f"  {parent.sweep}" if parent.sweep else ""
        typer.echo(f"{parent.run_id}  {parent.workflow}  {parent.status}  {when}{swept}")
        if parent.error:
            typer.echo(f"    error: {parent.error}")
        for child in parent.stages:
            headline = "  ".join(f"{k} {v:.3g}" for k, v in child.headline.items())
            typer.echo(f"    {child.name:<12} {child.state:<9} {headline}")


def console_script() -> None:
    """``lever-flow``."""
    stopping.stop_like_ctrl_c()
    try:
        with stopping.scratch_directory():
            app()
    except SystemExit as done:
        if stopping.stopped():
            stopping.exit_within_grace(done.code if isinstance(done.code, int) else stopping.exit_code())
        raise


if __name__ == "__main__":
    console_script()
