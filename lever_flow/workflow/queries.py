"""What a store holds, as ``lever-flow runs`` and ``view`` ask it: the recent workflow runs with their
stages' headline metrics, and which Rerun recordings show a workflow or stage run, a stage, an episode."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mlflow

from lever_flow import owners, tracking
from lever_flow.episodes.files import RECORDINGS_DIR, recording_file
from lever_flow.workflow.artefacts import (
    DEPLOY_EPISODES_DIR,
    EXPLAIN_CHECKS,
    EXPLAIN_DIR,
    EXPLAIN_RECORDING,
    TEST_EPISODES_DIR,
)
from lever_flow.workflow.engine import finished_stages, stage_results

EPISODE_DIRS = (DEPLOY_EPISODES_DIR, TEST_EPISODES_DIR)  # a stage's reviewed episodes, deploy's first


@dataclass(frozen=True)
class StageSummary:
    name: str
    state: str  # the run's status, or CACHED when it reuses another run's results
    headline: dict[str, float]  # of tracking.HEADLINE_METRICS, those the run has


@dataclass(frozen=True)
class WorkflowRunSummary:
    run_id: str
    workflow: str  # the workflow's name; for a deploy outside any workflow, "deploy MODEL_URI"
    status: str
    start_time_ms: int
    tags: dict[str, str]
    stages: list[StageSummary]

    @property
    def error(self) -> str | None:
        return self.tags.get(tracking.ERROR_TAG)

    @property
    def sweep(self) -> str | None:
        """ "sweep <id>: <grid point> seed <n>" for a run of a sweep."""
        t = self.tags
        if tracking.SWEEP_RUN_TAG not in t:
            return None
        return f"sweep {t[tracking.SWEEP_RUN_TAG][:8]}: {t[tracking.VARIANT_TAG]} seed {t[tracking.SEED_TAG]}"


def recent_workflow_runs(limit: int) -> list[WorkflowRunSummary]:
    """The ``limit`` most recent workflow runs of every experiment, and deploys run outside any workflow
    (``lever-flow deploy MODEL_URI``), newest first, with their stages; runs whose process was killed
    (kill -9) are marked KILLED first, so that none is shown RUNNING."""
    experiments = [e.experiment_id for e in mlflow.search_experiments()]
    if not experiments:
        return []
    owners.end_orphans(experiments)

    def newest(tag: str) -> list[mlflow.entities.Run]:
        return mlflow.search_runs(
            experiments,
            filter_string=f"tags.`{tag}` != ''",
            order_by=["attributes.start_time DESC"],
            max_results=limit,
            output_format="list",
        )

    summaries = [
        _summary(parent, parent.data.tags[tracking.tag("workflow")], stage_results(parent.info.run_id))
        for parent in newest(tracking.tag("workflow"))
    ] + [
        _summary(deploy, _deployed(deploy.data.tags), [(deploy, deploy.data.metrics)])
        for deploy in newest(tracking.MODEL_URI_TAG)
    ]
    return sorted(summaries, key=lambda s: s.start_time_ms, reverse=True)[:limit]


def _deployed(tags: dict[str, str]) -> str:
    """What a deploy outside any workflow ran: "deploy MODEL_URI (MODEL/VERSION)"."""
    version = tags.get(tracking.POLICY_VERSION_TAG)
    return f"deploy {tags[tracking.MODEL_URI_TAG]}" + (f" ({version})" if version else "")


def _summary(run: mlflow.entities.Run, workflow: str, stages: list) -> WorkflowRunSummary:
    return WorkflowRunSummary(
        run_id=run.info.run_id,
        workflow=workflow,
        status=run.info.status,
        start_time_ms=run.info.start_time,
        tags=dict(run.data.tags),
        stages=[
            StageSummary(
                name=stage.data.tags.get(tracking.tag("stage"), stage.info.run_name),
                state="CACHED" if tracking.tag("cached_from") in stage.data.tags else stage.info.status,
                headline={k: metrics[k] for k in tracking.HEADLINE_METRICS if k in metrics},
            )
            for stage, metrics in stages
        ],
    )


class RecordingNotFound(LookupError):
    """The run, stage or episode asked for has no recording; the message says which."""


def _recordings(run_id: str) -> tuple[str, list[str]] | None:
    """The episode folder of a stage run that holds recordings, and their artefact paths."""
    client = mlflow.MlflowClient()
    for folder in EPISODE_DIRS:
        files = [a.path for a in client.list_artifacts(run_id, f"{folder}/{RECORDINGS_DIR}")]
        if files:
            return folder, files
    return None


def _explanation(run_id: str) -> list[tuple[str, str]] | None:
    """An explain run's attributions recording and the replay of the episode it explains (one recording id:
    Rerun opens them as one), or None for a run of another kind."""
    if mlflow.get_run(run_id).data.tags.get(tracking.tag("kind")) != "explain":
        return None
    try:
        checks = mlflow.artifacts.load_dict(f"runs:/{run_id}/{EXPLAIN_DIR}/{EXPLAIN_CHECKS}")
    except mlflow.exceptions.MlflowException:
        return None
    replay = f"{DEPLOY_EPISODES_DIR}/{recording_file(checks['explained_episode'])}"
    return [(checks["deploy_run"], replay), (run_id, f"{EXPLAIN_DIR}/{EXPLAIN_RECORDING}")]


def find_recordings(run_id: str, stage: str | None = None, episode: int = 0) -> list[tuple[str, str]]:
    """(run id, artefact path) of the recordings to open: episode ``episode``'s, or for an explain stage the
    explained episode's replay and its attributions. ``run_id`` is a stage run or a workflow run; of a
    workflow run, ``stage`` picks the stage (default: the last finished stage with episode recordings)."""
    try:
        run = mlflow.get_run(run_id)
    except mlflow.exceptions.MlflowException:
        raise RecordingNotFound(f"no run {run_id!r} in {mlflow.get_tracking_uri()}") from None
    if tracking.tag("workflow") in run.data.tags:
        stages = finished_stages(run_id)
        if stage is not None:
            if stage not in stages:
                known = ", ".join(stages) or "none"
                raise RecordingNotFound(
                    f"workflow run {run_id!r} has no finished stage {stage!r} (finished: {known})"
                )
            candidates = [(stage, stages[stage])]
        else:
            candidates = list(reversed(stages.items()))
    else:
        name = run.data.tags.get(tracking.tag("stage"), run.info.run_name)
        if stage is not None and name != stage:
            raise RecordingNotFound(f"run {run_id!r} is the run of stage {name!r}, not {stage!r}")
        candidates = [(name, run.data.tags.get(tracking.tag("cached_from"), run_id))]
    if len(candidates) == 1:
        explanation = _explanation(candidates[0][1])
        if explanation is not None:
            return explanation
    for name, stage_run in candidates:
        found = _recordings(stage_run)
        if found is None:
            continue
        folder, files = found
        path = f"{folder}/{recording_file(episode)}"
        if path not in files:
            raise RecordingNotFound(
                f"stage {name!r} (run {stage_run}) has no episode {episode} "
                f"(it recorded episodes 0-{len(files) - 1})"
            )
        return [(stage_run, path)]
    if len(candidates) == 1:
        name, stage_run = candidates[0]
        raise RecordingNotFound(f"stage {name!r} (run {stage_run}) has no Rerun recordings")
    raise RecordingNotFound(f"workflow run {run_id!r} has no stage with Rerun recordings")


def download_recordings(recordings: list[tuple[str, str]], cache: Path) -> list[str]:
    """Local paths of ``find_recordings``' (run id, artefact path) pairs, downloaded under ``cache``."""
    return [
        mlflow.artifacts.download_artifacts(
            run_id=run, artifact_path=path, dst_path=str(cache / run / Path(path).parent)
        )
        for run, path in recordings
    ]
