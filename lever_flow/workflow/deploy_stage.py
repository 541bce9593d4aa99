"""The ``deploy`` stage: the upstream policy on the real arm (or the emulator) for the test episodes."""

from __future__ import annotations

import tempfile

import mlflow
import numpy as np

from envs.emulator.process import EmulatorProcess
from envs.hardware.errors import HardwareError
from envs.hardware.sim import hardware_env
from envs.task import NonFiniteAction
from lever_flow import review, tracking
from lever_flow.agent.checkpoint import load_policy
from lever_flow.episodes import EpisodeRecord, run_episode
from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import WorkflowError
from lever_flow.workflow.kinds import Upstream, needed_upstream
from lever_flow.workflow.schema import DeployParams
from lever_flow.workflow.train_stage import checkpoint_of


def run_deploy_stage(params: DeployParams, upstream: list[Upstream]) -> dict[str, float]:
    """Run the episodes inside the active MLflow run and log them under ``episodes/``."""
    source = needed_upstream("deploy", upstream)
    with tempfile.TemporaryDirectory() as workdir:
        checkpoint = mlflow.artifacts.download_artifacts(
            run_id=source.run_id, artifact_path=artefacts.CHECKPOINT, dst_path=workdir
        )
        policy = checkpoint_of(source.run_id, load_policy, checkpoint)
    mlflow.set_tag(tracking.tag("policy_from"), source.run_id)
    hardware = params.hardware
    episodes = [{"lever_position": hardware.lever_position, **options} for options in params.episodes]
    emulator = None
    records: list[EpisodeRecord] = []
    try:
        if params.emulate:
            emulator = EmulatorProcess(hardware, faults=tuple(params.emulator_faults))
            hardware = emulator.config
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
        if isinstance(error, (HardwareError, NonFiniteAction)):
            # a failed torque-off is raised on the way out of the fault that led there: say both
            cause = None if error.__suppress_context__ else error.__context__
            also = f"{cause}; then " if isinstance(cause, (HardwareError, NonFiniteAction)) else ""
            raise WorkflowError(f"deploy: {also}{error}") from None
        raise
    finally:
        if emulator is not None:
            emulator.stop()
            mlflow.log_text(emulator.log(), artefacts.EMULATOR_LOG)
    summary = review.log_episodes(records, artefacts.DEPLOY_EPISODES_DIR)
    metrics = {
        tracking.METRIC_DEPLOY_SUCCESS: summary["success_rate"],
        tracking.METRIC_DEPLOY_FINAL_ERROR: summary["final_error_mean"],
        **control_rate(records),
    }
    mlflow.log_metrics(metrics)
    return metrics


def control_rate(records: list[EpisodeRecord]) -> dict[str, float]:
    """The achieved control rate over all steps, and the longest step period."""
    periods = np.concatenate([np.diff(r.times) for r in records])
    return {
        tracking.METRIC_DEPLOY_CONTROL_HZ: float(1.0 / periods.mean()),
        tracking.METRIC_DEPLOY_WORST_PERIOD: float(periods.max()),
    }
