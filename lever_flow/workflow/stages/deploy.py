"""The ``deploy`` stage: the upstream policy on the real arm (or the emulator) for the test episodes."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import mlflow
import numpy as np
import torch

from envs.emulator.process import EmulatorProcess
from envs.hardware.errors import HardwareError
from envs.hardware.robot import HardwareConfig
from envs.hardware.sim import hardware_env
from envs.task import NonFiniteAction
from lever_flow import owners, stopping, store, tracking
from lever_flow.agent.networks import StatePolicy
from lever_flow.episodes import review
from lever_flow.episodes.record import EpisodeRecord, run_episode
from lever_flow.workflow import artefacts, registry
from lever_flow.workflow.errors import WorkflowError, error_line
from lever_flow.workflow.kinds import Upstream, needed_upstream
from lever_flow.workflow.schema import DeployParams


def run_deploy_stage(params: DeployParams, upstream: list[Upstream]) -> dict[str, float]:
    """Run the episodes inside the active MLflow run and log them under ``episodes/``."""
    source = needed_upstream("deploy", upstream)
    with stopping.work_folder() as workdir:
        policy = registry.train_run_policy(source.run_id, workdir)
    return deploy_policy(params, policy, source.run_id)


def deploy_policy(params: DeployParams, policy: StatePolicy, train_run_id: str) -> dict[str, float]:
    """Run ``policy`` (the policy model of train run ``train_run_id``) for the episodes on the arm or the
    emulator inside the active MLflow run, log them under ``episodes/``, and say in the Model Registry
    which version ran. What a deploy stage and ``lever-flow deploy MODEL_URI`` both do."""
    mlflow.set_tag(tracking.tag("policy_from"), train_run_id)
    episodes = [{"lever_position": params.hardware.lever_position, **options} for options in params.episodes]
    records: list[EpisodeRecord] = []
    try:
        with arm_config(params) as hardware:
            env = hardware_env(
                hardware, params.task, emulated=params.emulate, say=lambda line: print(line, flush=True)
            )
            try:
                for options in episodes:
                    records.append(run_episode(env, policy, options=options))
            finally:
                env.close()
    except BaseException as error:
        if records:  # a fault or Ctrl-C part-way: the episodes the arm finished stay reviewable
            review.log_episodes(records, artefacts.DEPLOY_EPISODES_DIR)
        if (failure := hardware_failure("deploy", error)) is not None:
            raise failure from None
        raise
    summary = review.log_episodes(records, artefacts.DEPLOY_EPISODES_DIR)
    mlflow.log_input(review.episodes_dataset(records, DEPLOY_DATASET), context="evaluation")
    metrics = {
        tracking.METRIC_DEPLOY_SUCCESS: summary["success_rate"],
        tracking.METRIC_DEPLOY_FINAL_ERROR: summary["final_error_mean"],
        **control_rate(records),
    }
    mlflow.log_metrics(metrics)
    registry.record_deployment(train_run_id, solved_every_episode=summary["success_rate"] == 1.0)
    return metrics


DEPLOY_DATASET = "deployed episodes"  # the MLflow dataset of what a deploy ran


def deploy_model(model_uri: str, params: DeployParams) -> tuple[str, dict[str, float]]:
    """Deploy the registered or logged policy model ``model_uri`` outside any workflow, in a run of its own
    in the ``deploys`` experiment, as a deploy stage would; the run's id and its metrics. The run ends
    FAILED (with the error's line) or KILLED (Ctrl-C, SIGTERM) when the deploy does."""
    train_run = registry.source_run(model_uri)
    with stopping.work_folder() as workdir:
        policy = registry.load_registered_policy(model_uri, workdir)
    experiment = tracking.experiment_id(
        store.DEPLOYS_EXPERIMENT, "policies from the Model Registry on the arm or its emulator"
    )
    tags = {
        **owners.owner_tags(),
        tracking.tag("kind"): "deploy",
        tracking.MODEL_URI_TAG: model_uri,
        tracking.TORCH_THREADS_TAG: str(torch.get_num_threads()),
    }
    run = mlflow.start_run(experiment_id=experiment, run_name="deploy", tags=tags)
    with tracking.ending_runs(error_line):
        mlflow.log_params(tracking.flatten(params.model_dump(mode="json"), "deploy"))
        metrics = deploy_policy(params, policy, train_run)
    return run.info.run_id, metrics


@contextlib.contextmanager
def arm_config(params: DeployParams) -> Iterator[HardwareConfig]:
    """The hardware config of the arm ``params`` runs on: with ``emulate``, the ports of an emulator started
    here (its faults, its reality), stopped after with what it said logged in the active run."""
    if not params.emulate:
        yield params.hardware
        return
    emulator = EmulatorProcess(
        params.hardware, tuple(params.emulator_faults), reality=params.emulator_reality
    )
    try:
        yield emulator.config
    finally:
        emulator.stop()
        mlflow.log_text(emulator.log(), artefacts.EMULATOR_LOG)


def hardware_failure(command: str, error: BaseException) -> WorkflowError | None:
    """A fault of the arm, ``error``, as the one line ``command`` fails with, saying also the fault that led
    to it when turning the torque off failed on the way out; None for any other error."""
    if not isinstance(error, (HardwareError, NonFiniteAction)):
        return None
    cause = None if error.__suppress_context__ else error.__context__
    also = f"{cause}; then " if isinstance(cause, (HardwareError, NonFiniteAction)) else ""
    return WorkflowError(f"{command}: {also}{error}")


def control_rate(records: list[EpisodeRecord]) -> dict[str, float]:
    """The achieved control rate over all steps, and the longest step period."""
    periods = np.concatenate([np.diff(r.times) for r in records])
    return {
        tracking.METRIC_DEPLOY_CONTROL_HZ: float(1.0 / periods.mean()),
        tracking.METRIC_DEPLOY_WORST_PERIOD: float(periods.max()),
    }
