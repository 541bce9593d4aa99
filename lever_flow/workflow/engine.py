"""Run a workflow: stages in dependency order, one MLflow parent run, a nested child run per stage;
unchanged stages are reused, failures and interruptions are recorded, never left RUNNING."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import mlflow

from lever_flow import owners, source, stopping, threads, tracking
from lever_flow.tracking import ERROR_TAG
from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import Interrupted, StageFailed, WorkflowError, error_line
from lever_flow.workflow.kinds import KINDS, StageRunner, Upstream
from lever_flow.workflow.loader import LoadedWorkflow, dump_workflow


@dataclass
class StageOutcome:
    name: str
    run_id: str
    cached: bool
    metrics: dict[str, float]


def _plain(value):
    if is_dataclass(value):
        return _plain(asdict(value))
    if hasattr(value, "model_dump"):
        return _plain(value.model_dump())
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def content_hash(document: dict) -> str:
    """A short, stable hash of a JSON-able document (cache and rerun keys)."""
    blob = json.dumps(document, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def stage_hash(kind: str, params, upstream_hashes: list[str], code: str) -> str:
    """What a stage's result depends on: its kind and resolved parameters, its inputs, the code."""
    return content_hash({"kind": kind, "params": _plain(params), "upstream": upstream_hashes, "code": code})


def _cached_run(experiment_id: str, stage: str, config_hash: str) -> str | None:
    runs = mlflow.search_runs(
        [experiment_id],
        filter_string=(
            f"tags.`{tracking.tag('stage')}` = '{stage}' and "
            f"tags.`{tracking.tag('config_hash')}` = '{config_hash}' and "
            f"attributes.status = 'FINISHED' and tags.`{tracking.tag('cached_from')}` IS NULL"
        ),
        order_by=["attributes.start_time DESC"],
        max_results=1,
        output_format="list",
    )
    return runs[0].info.run_id if runs else None


def _stage_runner(kind: str) -> StageRunner:
    return KINDS[kind].load_runner()


def check_output(upstream: Upstream) -> None:
    """Refuse, before any run starts, a finished upstream run without the artefact its kind hands on."""
    output = KINDS[upstream.kind].output
    if output is None:
        return
    logged = {
        a.path for a in mlflow.MlflowClient().list_artifacts(upstream.run_id, Path(output).parent.as_posix())
    }
    if output not in logged:
        raise WorkflowError(
            f"upstream stage {upstream.stage!r} (run {upstream.run_id}) has no {output} artefact to use"
        )


def finished_stages(parent_run_id: str) -> dict[str, str]:
    """Stages of a workflow run that finished: stage -> the run holding its results."""
    children = mlflow.search_runs(
        search_all_experiments=True,
        filter_string=f"tags.`mlflow.parentRunId` = '{parent_run_id}' and attributes.status = 'FINISHED'",
        output_format="list",
    )
    done = {}
    for run in sorted(children, key=lambda r: r.info.start_time):
        stage = run.data.tags.get(tracking.tag("stage"))
        if stage:
            done[stage] = run.data.tags.get(tracking.tag("cached_from"), run.info.run_id)
    return done


def _workflow_run(run_id: str, workflow_name: str | None = None):
    try:
        run = mlflow.get_run(run_id)
    except mlflow.exceptions.MlflowException:
        raise WorkflowError(f"no workflow run {run_id!r} in {mlflow.get_tracking_uri()}") from None
    name = run.data.tags.get(tracking.tag("workflow"))
    if name is None:
        raise WorkflowError(f"run {run_id!r} is not a workflow run (it is a stage or another tool's run)")
    if workflow_name is not None and name != workflow_name:
        raise WorkflowError(f"run {run_id!r} is a run of workflow {name!r}, not {workflow_name!r}")
    return run


def run_workflow(
    loaded: LoadedWorkflow,
    *,
    force: tuple[str, ...] = (),
    tracking_uri: str | None = None,
    resume_run_id: str | None = None,
    only: str | None = None,
    tags: dict[str, str] | None = None,
    echo: Callable[[str], None] = print,
) -> str:
    """Run the stages of a workflow; returns the workflow run's id.

    ``resume_run_id`` continues that workflow run: stages it finished are kept, the rest run. With
    ``only``, just that stage runs (again) inside the given workflow run, on its upstream stages' results.
    ``tags`` go on a new workflow run (a sweep's, for instance). A run that fails records its error in the
    tag ``lever_flow.error``; a ``WorkflowError`` then comes as ``StageFailed``, Ctrl-C as ``Interrupted``.
    """
    workflow = loaded.workflow
    for name in (*force, *([only] if only else [])):
        if name not in workflow.stages:
            raise WorkflowError(f"no stage {name!r} in {loaded.path} (stages: {', '.join(workflow.stages)})")
    tracking.configure(tracking_uri, existing=resume_run_id is not None)
    done = _finished_before(loaded, resume_run_id, only) if resume_run_id is not None else {}
    # refuse before any run exists, not half-way through; after the checks above, which answer in a
    # second without the runners' imports (torch, TorchRL, SHAP: seconds more)
    for name in workflow.order() if only is None else [only]:
        _stage_runner(workflow.stages[name].kind)
    run = _Pass(loaded, tracking.experiment_id(workflow.name, workflow.description), echo)
    parent = _open_workflow_run(run, resume_run_id, only, tags)
    try:
        # the runs this process opened: the stage's, and the workflow run's unless it only added a stage
        with tracking.ending_runs(run.describe):
            if resume_run_id is None:  # what --resume and `stage` run again
                mlflow.log_text(dump_workflow(loaded.document), artefacts.WORKFLOW)
            for name in workflow.order():
                run.hashes[name] = _stage_key(run, name)
                runs_now = name == only if only is not None else (name not in done or name in force)
                if runs_now:
                    _run_stage(run, name, parent.info.run_id, reuse=name not in force and name != only)
                elif name in done:  # its finished run is what the stages after it start from
                    run.outcomes[name] = StageOutcome(name, done[name], True, {})
                    if only is None:
                        echo(f"{name}: finished earlier in this workflow run (run {done[name]})")
            if resume_run_id is not None and only is None and ERROR_TAG in parent.data.tags:
                # resumed to its end: no error
                mlflow.MlflowClient().delete_tag(parent.info.run_id, ERROR_TAG)
    except KeyboardInterrupt:
        raise Interrupted(parent.info.run_id, run.current, workflow_marked=only is None) from None
    except (WorkflowError, OSError) as error:
        raise StageFailed(run.describe(error), parent.info.run_id, run.current) from None
    return parent.info.run_id


@dataclass
class _Pass:
    """One command's pass over a workflow's stages: what they share, and the stage that is running."""

    loaded: LoadedWorkflow
    experiment_id: str
    echo: Callable[[str], None]
    commit: str = field(default_factory=lambda: tracking.code_version())  # provenance, for the UI
    code: str = field(default_factory=lambda: source.source_hash())  # what a cache key holds
    outcomes: dict[str, StageOutcome] = field(default_factory=dict)
    hashes: dict[str, str] = field(default_factory=dict)
    current: str | None = None

    def describe(self, error: BaseException) -> str:
        """The error's line for the runs' record; a store or disk that failed says which stage met it."""
        line = error_line(error)
        if not isinstance(error, OSError):
            return line
        return (
            f"stage {self.current}: {line}"
            if self.current
            else f"workflow {self.loaded.workflow.name}: {line}"
        )


def _finished_before(loaded: LoadedWorkflow, resume_run_id: str, only: str | None) -> dict[str, str]:
    """The stages workflow run ``resume_run_id`` finished (name -> run id), once it is checked that it can
    be resumed as ``loaded`` (``only``: that stage alone) and that what the stages to run start from is
    there."""
    workflow = loaded.workflow
    _check_not_running(_workflow_run(resume_run_id, workflow.name))
    _check_unchanged(loaded, resume_run_id, only)
    done = finished_stages(resume_run_id)
    if only is not None:
        missing = [need for need in workflow.stages[only].needs if need not in done]
        if missing:
            raise WorkflowError(
                f"stage {only!r} needs {missing[0]!r}, which has no finished run in workflow run "
                f"{resume_run_id}"
            )
    to_run = [only] if only is not None else [name for name in workflow.order() if name not in done]
    for name in to_run:  # the artefacts these stages will start from must be there
        for need in workflow.stages[name].needs:
            if need in done:
                check_output(Upstream(need, workflow.stages[need].kind, done[need]))
    return done


def _open_workflow_run(run: _Pass, resume_run_id: str | None, only: str | None, tags: dict[str, str] | None):
    """The workflow run the stage runs go under: a new one, the one resumed (claimed for this process), or,
    for ``only``, the given one as it is (a stage run added to a run that another command started keeps
    that run's record, status and error, as it was: nothing opens it)."""
    if only is not None:
        return mlflow.get_run(resume_run_id)
    if resume_run_id is not None:
        if not owners.claim(resume_run_id):  # another command resumed it since the check above
            raise WorkflowError(
                f"workflow run {resume_run_id} is being resumed by another command "
                f"({owners.owner(mlflow.get_run(resume_run_id))}): let it finish"
            )
        parent = mlflow.start_run(run_id=resume_run_id)
        mlflow.set_tags(owners.owner_tags())  # this process runs it now (on a tracking server: claim did not)
        return parent
    workflow = run.loaded.workflow
    return mlflow.start_run(
        experiment_id=run.experiment_id,
        run_name=workflow.name,
        tags={
            tracking.tag("workflow"): workflow.name,
            tracking.tag("file"): str(run.loaded.path),
            "mlflow.source.git.commit": run.commit,
            tracking.SOURCE_HASH_TAG: run.code,
            "mlflow.source.name": "lever-flow run",
            **owners.owner_tags(),
            **(tags or {}),
        },
    )


def _stage_key(run: _Pass, name: str) -> str:
    """The cache key of stage ``name``, once the stages before it have theirs."""
    workflow = run.loaded.workflow
    stage = workflow.stages[name]
    # a hardware stage's results are new every run: what depends on them is keyed by that run
    inputs = [
        run.outcomes[n].run_id
        if KINDS[workflow.stages[n].kind].hardware and n in run.outcomes
        else run.hashes[n]
        for n in stage.needs
    ]
    return stage_hash(stage.kind, run.loaded.stage_params(name), inputs, run.code)


def _run_stage(run: _Pass, name: str, parent_run_id: str, *, reuse: bool) -> None:
    """Stage ``name`` in a child run of its own: taken from an earlier run with the same key if ``reuse``
    finds one (never a hardware stage's), else run."""
    workflow = run.loaded.workflow
    stage, params = workflow.stages[name], run.loaded.stage_params(name)
    kind = KINDS[stage.kind]
    cached = _cached_run(run.experiment_id, name, run.hashes[name]) if reuse and not kind.hardware else None
    tags = {
        tracking.tag("stage"): name,
        tracking.tag("kind"): stage.kind,
        tracking.tag("config_hash"): run.hashes[name],
        "mlflow.source.git.commit": run.commit,
        tracking.SOURCE_HASH_TAG: run.code,
        **owners.owner_tags(),
    }
    # not `with`: it would mark the run FAILED on Ctrl-C too; ending_runs ends it with the workflow run
    run.current = name
    # with MLflow's system metrics (CPU, memory) of the runs that compute: a slow one says why
    child = mlflow.start_run(
        experiment_id=run.experiment_id,
        run_name=name,
        nested=True,
        parent_run_id=parent_run_id,
        tags=tags,
        log_system_metrics=cached is None,
    )
    mlflow.log_params(tracking.flatten(_plain(params), name))
    upstream = [Upstream(n, workflow.stages[n].kind, run.outcomes[n].run_id) for n in stage.needs]
    for need in upstream:  # lineage: which run each input came from
        mlflow.set_tag(tracking.tag(f"upstream.{need.stage}"), need.run_id)
    if cached is not None:
        mlflow.set_tag(tracking.tag("cached_from"), cached)
        run.echo(f"{name}: cached (run {cached})")
        run.outcomes[name] = StageOutcome(name, cached, True, mlflow.get_run(cached).data.metrics)
    else:
        run.echo(f"{name}: running ({stage.kind}, run {child.info.run_id})")
        with threads.torch_threads(kind.torch_threads(params)) as count:
            mlflow.set_tag(tracking.TORCH_THREADS_TAG, str(count))
            metrics = _stage_runner(stage.kind)(params, upstream)
        run.outcomes[name] = StageOutcome(name, child.info.run_id, False, metrics)
        run.echo(f"{name}: done " + " ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
    mlflow.end_run()
    run.current = None


def _check_not_running(run) -> None:
    """Refuse to resume a workflow run that its process still runs; one whose process died without ending
    it (kill -9) is marked KILLED first, with its stage runs."""
    if run.info.status != "RUNNING":
        return
    alive = owners.owner_alive(run)
    if alive is None:
        raise WorkflowError(
            f"workflow run {run.info.run_id} is RUNNING, by {owners.owner(run)}, which cannot be checked "
            "from here: resume it there once it has stopped"
        )
    if alive:
        raise WorkflowError(
            f"workflow run {run.info.run_id} is still running ({owners.owner(run)}): stop it first, or "
            "start a new run"
        )
    owners.end_orphans([run.info.experiment_id])


def resumed_workflow(
    file: LoadedWorkflow,
    run_id: str,
    overrides: tuple[str, ...] = (),
    tracking_uri: str | None = None,
    echo: Callable[[str], None] = print,
) -> LoadedWorkflow:
    """What ``--resume run_id`` runs: the workflow that run recorded (a sweep's seeds and grid point
    included), with ``overrides``; ``file`` must be a file of the same workflow and stages. Where ``file``
    says otherwise, the run keeps what it recorded, and ``echo`` says so."""
    tracking.configure(tracking_uri, existing=True)
    _workflow_run(run_id, file.workflow.name)
    recorded = _logged_workflow(run_id, overrides)
    if set(recorded.workflow.stages) != set(file.workflow.stages):
        raise WorkflowError(
            f"{file.path} has stages {', '.join(file.workflow.stages)}; workflow run {run_id} has "
            f"{', '.join(recorded.workflow.stages)}: a resumed run keeps its stages (start a new run instead)"
        )
    differ = [
        (key, now, before)
        for name in file.workflow.order()
        for key, before, now in _changed(recorded.stage_params(name), file.stage_params(name), name)
    ]
    if differ:
        key, now, before = differ[0]
        more = f" and {len(differ) - 1} more" if len(differ) > 1 else ""
        echo(
            f"resuming workflow run {run_id} with the parameters it recorded: {file.path} says {key}={now}"
            f"{more}, the run keeps {key}={before}"
        )
    return recorded


def _changed(before, now, prefix: str) -> list[tuple[str, str | None, str | None]]:
    """(key, before, now) of each flat parameter that differs between two stages' parameters."""
    old, new = tracking.flatten(_plain(before), prefix), tracking.flatten(_plain(now), prefix)
    return [
        (key, old.get(key), new.get(key))
        for key in sorted(old.keys() | new.keys())
        if old.get(key) != new.get(key)
    ]


def _check_unchanged(loaded: LoadedWorkflow, run_id: str, only: str | None) -> None:
    """Refuse parameters that differ from those workflow run ``run_id`` ran with, but in stage ``only``
    (the one stage run again): a resumed run keeps its parameters, and the stages it keeps theirs."""
    ran = _logged_workflow(run_id)
    if set(ran.workflow.stages) != set(loaded.workflow.stages):
        raise WorkflowError(
            f"{loaded.path} has stages {', '.join(loaded.workflow.stages)}; workflow run {run_id} has "
            f"{', '.join(ran.workflow.stages)}: a resumed run keeps its stages (start a new run instead)"
        )
    for name in loaded.workflow.order():
        if name == only:
            continue
        changed = _changed(ran.stage_params(name), loaded.stage_params(name), name)
        if not changed:
            continue
        key, before, now = changed[0]
        if only is not None:
            raise WorkflowError(
                f"{key}={now}: stage {name!r} does not run again (only {only!r} does) and keeps "
                f"workflow run {run_id}'s {key}={before}; override only {only}.*"
            )
        raise WorkflowError(
            f"{key}={now}, but workflow run {run_id} ran with {key}={before}: a resumed "
            "run keeps its parameters (drop the override or edit, or start a new run without --resume)"
        )


def stage_results(run_id: str) -> list[tuple[mlflow.entities.Run, dict[str, float]]]:
    """The stage runs of workflow run ``run_id`` in the order they started, each with its metrics (a cached
    stage's are those of the run it reused)."""
    children = mlflow.search_runs(
        [mlflow.get_run(run_id).info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{run_id}'",
        output_format="list",
    )
    results = []
    for child in sorted(children, key=lambda run: run.info.start_time):
        source = child.data.tags.get(tracking.tag("cached_from"))
        results.append((child, child.data.metrics if source is None else mlflow.get_run(source).data.metrics))
    return results


def workflow_of_run(run_id: str, overrides: tuple[str, ...] = (), tracking_uri: str | None = None):
    """The resolved workflow a workflow run ran (its ``workflow.yaml`` artefact), overrides applied."""
    tracking.configure(tracking_uri, existing=True)
    _workflow_run(run_id)
    return _logged_workflow(run_id, overrides)


def _logged_workflow(run_id: str, overrides: tuple[str, ...] = ()) -> LoadedWorkflow:
    """The ``workflow.yaml`` of workflow run ``run_id`` in the current store, loaded with ``overrides``."""
    from lever_flow.workflow.loader import load_workflow

    shown = f"<workflow run {run_id}>/{artefacts.WORKFLOW}"  # what messages should name
    with stopping.work_folder() as workdir:
        path = mlflow.artifacts.download_artifacts(
            run_id=run_id, artifact_path=artefacts.WORKFLOW, dst_path=workdir
        )
        try:
            loaded = load_workflow(path, overrides)
        except WorkflowError as error:  # an override it refuses: named by the run, not the download
            raise WorkflowError(str(error).replace(str(path), shown)) from None
    loaded.path = Path(shown)
    return loaded
