"""Run a workflow: stages in dependency order, one MLflow parent run, a nested child run per stage;
unchanged stages are reused, failures and interruptions are recorded, never left RUNNING."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, is_dataclass

import mlflow
import yaml
from mlflow.entities import RunStatus

from lever_flow import tracking
from lever_flow.workflow.loader import LoadedWorkflow, WorkflowError

HARDWARE_KINDS = {"deploy"}  # always run: the world is not a cache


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


def stage_hash(kind: str, params, upstream_hashes: list[str], code: str) -> str:
    """What a stage's result depends on: its kind and resolved parameters, its inputs, the code."""
    blob = json.dumps(
        {"kind": kind, "params": _plain(params), "upstream": upstream_hashes, "code": code}, sort_keys=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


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


def _stage_runner(kind: str) -> Callable:
    if kind == "train":
        from lever_flow.workflow.train_stage import run_train_stage

        return run_train_stage
    raise WorkflowError(f"stage kind {kind!r} is not available yet (its issue has not landed)")


def run_workflow(
    loaded: LoadedWorkflow,
    *,
    force: tuple[str, ...] = (),
    tracking_uri: str | None = None,
    echo: Callable[[str], None] = print,
) -> str:
    """Run every stage; returns the parent run's id."""
    workflow = loaded.workflow
    unknown = [name for name in force if name not in workflow.stages]
    if unknown:
        raise WorkflowError(
            f"--force {unknown[0]!r}: no such stage in {loaded.path} (stages: {', '.join(workflow.stages)})"
        )
    order = workflow.order()
    for name in order:  # refuse before any run exists, not half-way through
        _stage_runner(workflow.stages[name].kind)
    tracking.configure(tracking_uri)
    experiment_id = tracking.experiment_id(workflow.name)
    code = tracking.code_version()
    outcomes: dict[str, StageOutcome] = {}
    hashes: dict[str, str] = {}
    parent = mlflow.start_run(
        experiment_id=experiment_id,
        run_name=workflow.name,
        tags={
            tracking.tag("workflow"): workflow.name,
            tracking.tag("file"): str(loaded.path),
            "mlflow.source.git.commit": code,
            "mlflow.source.name": "lever-flow run",
        },
    )
    try:
        mlflow.log_text(yaml.safe_dump(loaded.document, sort_keys=False), "workflow.yaml")
        for name in order:
            stage = workflow.stages[name]
            params = loaded.stage_params(name)
            hashes[name] = stage_hash(stage.kind, params, [hashes[n] for n in stage.needs], code)
            tags = {
                tracking.tag("stage"): name,
                tracking.tag("kind"): stage.kind,
                tracking.tag("config_hash"): hashes[name],
                "mlflow.source.git.commit": code,
            }
            upstream = next(
                (outcomes[n].run_id for n in stage.needs if workflow.stages[n].kind == "train"), None
            )
            cached = None
            if name not in force and stage.kind not in HARDWARE_KINDS:
                cached = _cached_run(experiment_id, name, hashes[name])
            with mlflow.start_run(
                experiment_id=experiment_id, run_name=name, nested=True, tags=tags
            ) as child:
                mlflow.log_params(tracking.flatten(_plain(params), name))
                if upstream is not None:
                    mlflow.set_tag(tracking.tag("upstream"), upstream)
                if cached is not None:
                    mlflow.set_tag(tracking.tag("cached_from"), cached)
                    metrics = mlflow.get_run(cached).data.metrics
                    echo(f"{name}: cached (run {cached})")
                    outcomes[name] = StageOutcome(name, cached, True, metrics)
                    continue
                echo(f"{name}: running ({stage.kind}, run {child.info.run_id})")
                metrics = _stage_runner(stage.kind)(params, upstream)
                outcomes[name] = StageOutcome(name, child.info.run_id, False, metrics)
                echo(f"{name}: done " + " ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
        mlflow.end_run()
    except KeyboardInterrupt:
        _end_all(RunStatus.to_string(RunStatus.KILLED))
        raise
    except BaseException:
        _end_all(RunStatus.to_string(RunStatus.FAILED))
        raise
    return parent.info.run_id


def _end_all(status: str) -> None:
    while mlflow.active_run() is not None:
        mlflow.end_run(status=status)
