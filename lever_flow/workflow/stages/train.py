"""The ``train`` stage: pretrain, or fine-tune from the upstream train stage, with or without the
demonstrations of an upstream demonstrate stage, tracked in MLflow."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import mlflow
import numpy as np
import torch
from mlflow.models import ModelSignature
from mlflow.types import Schema, TensorSpec
from tensordict import TensorDictBase

from envs import env_class
from envs.task import ACTION_SIZE, PAPER_TEST_EPISODES
from lever_flow import stopping, tracking
from lever_flow.agent.agent import Agent, TrainingDiverged, make_agent
from lever_flow.agent.checkpoint import (
    CheckpointError,
    fine_tune_agent,
    load_agent,
    save_checkpoint,
    save_policy,
)
from lever_flow.agent.loop import EpochMetrics, held_out_seeds, train
from lever_flow.episodes.demonstrations import Demonstrations
from lever_flow.episodes.record import run_episode, run_episodes, summary
from lever_flow.episodes.review import episodes_dataset, log_episodes
from lever_flow.workflow import artefacts, registry
from lever_flow.workflow.errors import WorkflowError
from lever_flow.workflow.kinds import Upstream, upstream_of_kind
from lever_flow.workflow.schema import TrainParams


def run_train_stage(params: TrainParams, upstream: list[Upstream]) -> dict[str, float]:
    """Train inside the active MLflow run; log metrics per epoch, the checkpoint and the policy model,
    then the held-out evaluation and the paper's five test episodes (plots, table, Rerun recordings)."""
    make_env = functools.partial(env_class(params.backend), params.task)
    seeds = held_out_seeds(params.agent.seed, params.eval_episodes)
    with stopping.work_folder() as workdir:
        demonstrations = upstream_demonstrations(upstream, workdir)
        agent = starting_agent(params, upstream, make_env, demonstrations, workdir, seeds)
        path = Path(workdir) / "agent.pt"
        try:
            result = train(
                make_env,
                params.agent,
                agent=agent,
                collection=params.collector,
                on_epoch=lambda metrics, agent: log_epoch(metrics, agent, path),
            )
        except TrainingDiverged as error:
            raise WorkflowError(str(error)) from None
        agent = result.agent
        if not result.history:  # log_epoch logged it already unless no epoch was left to train
            log_checkpoint(agent, path)
        model = log_policy(agent)
    held_out = log_evaluation(agent.state_policy(), make_env, seeds, agent.epoch)
    run = mlflow.get_run(mlflow.active_run().info.run_id)
    version_tags = {
        "workflow": mlflow.get_experiment(run.info.experiment_id).name,  # a workflow's experiment is its own
        "stage": run.data.tags.get(tracking.tag("stage"), run.info.run_name),
        "simulator": params.backend,
        "held_out_success": f"{held_out:.3f}",
    }
    registry.register_policy(model.model_uri, params.registered_model, version_tags)
    return {tracking.METRIC_EVAL_SUCCESS: held_out}


def upstream_demonstrations(upstream: list[Upstream], workdir: str) -> TensorDictBase | None:
    """The episodes of the upstream demonstrate stage, logged as the run's training input (None without
    one)."""
    shown = upstream_of_kind(upstream, "demonstrate")
    if shown is None:
        return None
    from lever_flow.workflow.stages.demonstrate import demonstrations_dataset

    recorded = Demonstrations.load(
        mlflow.artifacts.download_artifacts(
            run_id=shown.run_id, artifact_path=artefacts.DEMONSTRATIONS, dst_path=workdir
        )
    )
    mlflow.log_input(demonstrations_dataset(recorded, shown.run_id), context="training")
    return recorded.episodes


def starting_agent(
    params: TrainParams,
    upstream: list[Upstream],
    make_env,
    demonstrations: TensorDictBase | None,
    workdir: str,
    seeds: list[int],
) -> Agent:
    """The agent the stage trains: on from the last checkpoint of an interrupted attempt of this stage, or
    else fine-tuned from the upstream train stage's checkpoint (its zero-shot success logged), or fresh."""
    config = params.agent
    with contextlib.closing(make_env()) as env:
        agent = None
        start_from = upstream_of_kind(upstream, "train")
        if start_from is not None:  # fine-tune: start from the upstream stage's policy and critic
            checkpoint = mlflow.artifacts.download_artifacts(
                run_id=start_from.run_id, artifact_path=artefacts.CHECKPOINT, dst_path=workdir
            )
            agent = checkpoint_of(start_from.run_id, fine_tune_agent, checkpoint, config, env, demonstrations)
            mlflow.set_tag(tracking.tag("init_from"), start_from.run_id)
            zero_shot = summary(run_episodes(env, agent.state_policy(), seeds))
            mlflow.log_metric(tracking.METRIC_ZERO_SHOT_SUCCESS, zero_shot["success_rate"], step=0)
        attempt = interrupted_attempt()
        if attempt is not None:  # this stage was stopped part-way before: on from its last epoch
            Path(workdir, "attempt").mkdir()
            local = mlflow.artifacts.download_artifacts(
                run_id=attempt, artifact_path=artefacts.CHECKPOINT, dst_path=str(Path(workdir, "attempt"))
            )
            agent = checkpoint_of(attempt, load_agent, local, env, None, demonstrations)
            mlflow.set_tag(tracking.tag("resumed_from"), attempt)
            print(f"resuming from epoch {agent.epoch} of run {attempt}", flush=True)
        return agent if agent is not None else make_agent(env, config, demonstrations)


def log_epoch(metrics: EpochMetrics, agent: Agent, path: Path) -> None:
    """One epoch's metrics and the checkpoint it ends with."""
    cloning = {
        tracking.METRIC_TRAIN_BC_LOSS: metrics.bc_loss,
        tracking.METRIC_TRAIN_BC_FILTER_RATE: metrics.bc_filter_rate,
    }
    mlflow.log_metrics(
        {
            tracking.METRIC_TRAIN_SUCCESS: metrics.success_rate,
            "train/critic_loss": metrics.critic_loss,
            "train/actor_loss": metrics.actor_loss,
            "train/q_mean": metrics.q_mean,
            "perf/env_steps_per_s": metrics.env_steps_per_s,
            "perf/updates_per_s": metrics.updates_per_s,
            "perf/torch_threads": metrics.torch_threads,
            **{name: value for name, value in cloning.items() if value is not None},
        },
        step=metrics.epoch,
    )
    # every epoch, in the run: a stage stopped in any way (kill -9 too) goes on from here when its
    # workflow run is resumed
    log_checkpoint(agent, path)


def log_checkpoint(agent: Agent, path: Path) -> None:
    """The agent's checkpoint, with its replay: it resumes exactly, and a fine-tune downstream draws on its
    episodes (``upstream_replay_share``)."""
    save_checkpoint(agent, path, include_replay=True)
    mlflow.log_artifact(str(path), artifact_path=Path(artefacts.CHECKPOINT).parent.as_posix())


def log_evaluation(policy, make_env, seeds: list[int], step: int) -> float:
    """The policy's held-out episodes and the paper's five test episodes, logged (metrics, datasets, the
    test episodes reviewed); its held-out success."""
    with contextlib.closing(make_env()) as env:
        held_out_records = run_episodes(env, policy, seeds)
        held_out = summary(held_out_records)
        # the paper's test episodes fix the initial conditions; the seed fixes any randomised dynamics
        test = [run_episode(env, policy, seed=i, options=o) for i, o in enumerate(PAPER_TEST_EPISODES)]
    mlflow.log_metrics({tracking.EVAL_PREFIX + k: v for k, v in held_out.items()}, step=step)
    mlflow.log_input(episodes_dataset(held_out_records, HELD_OUT_DATASET), context="evaluation")
    mlflow.log_input(episodes_dataset(test, TEST_DATASET), context="evaluation")
    test_summary = log_episodes(test, artefacts.TEST_EPISODES_DIR)
    mlflow.log_metrics({tracking.TEST_PREFIX + k: v for k, v in test_summary.items()}, step=step)
    return held_out["success_rate"]


HELD_OUT_DATASET = "held-out episodes"  # MLflow dataset names: what scored a train run
TEST_DATASET = "the paper's test episodes"


def checkpoint_of(run_id: str, load, *args):
    """``load(*args)`` of a train run's checkpoint; one line naming the run if the file is not one (it was
    damaged, or planted in a shared store)."""
    try:
        return load(*args)
    except CheckpointError as error:
        raise WorkflowError(f"the checkpoint of train run {run_id}: {error}") from None


def interrupted_attempt() -> str | None:
    """The latest earlier run of the active stage run's stage, in the same workflow run and with the same
    parameters and code (its cache hash), that stopped before it finished, with an epoch's checkpoint."""
    own = mlflow.get_run(mlflow.active_run().info.run_id)
    tags = own.data.tags
    if "mlflow.parentRunId" not in tags:
        return None
    earlier = mlflow.search_runs(
        [own.info.experiment_id],
        filter_string=(
            f"tags.`mlflow.parentRunId` = '{tags['mlflow.parentRunId']}' and "
            f"tags.`{tracking.tag('stage')}` = '{tags[tracking.tag('stage')]}' and "
            f"tags.`{tracking.tag('config_hash')}` = '{tags[tracking.tag('config_hash')]}' and "
            "attributes.status != 'FINISHED' and attributes.status != 'RUNNING'"
        ),
        order_by=["attributes.start_time DESC"],
        output_format="list",
    )
    client = mlflow.MlflowClient()
    for run in earlier:
        logged = {
            a.path
            for a in client.list_artifacts(run.info.run_id, Path(artefacts.CHECKPOINT).parent.as_posix())
        }
        if artefacts.CHECKPOINT in logged:
            return run.info.run_id
    return None


def policy_signature(input_size: int) -> ModelSignature:
    """state[20] (followed by the policy's memory, if it has one) -> action[4]."""
    return ModelSignature(
        inputs=Schema([TensorSpec(np.dtype(np.float32), (-1, input_size), "state")]),
        outputs=Schema([TensorSpec(np.dtype(np.float32), (-1, ACTION_SIZE), "action")]),
    )


def log_policy(agent: Agent) -> mlflow.models.model.ModelInfo:
    """The policy artefact as an MLflow model (torch.export, dynamic batch: the example has two rows), with
    the policy file that deploy and explain load from it (``torch.export.load`` may unpickle what the
    archive holds; the policy file is tensors and plain values, read as checkpoints are)."""
    with stopping.work_folder() as workdir:
        policy_file = Path(workdir) / artefacts.POLICY_FILE
        save_policy(agent, policy_file)
        policy = agent.state_policy()
        return mlflow.pytorch.log_model(
            policy,
            name=artefacts.POLICY_MODEL,
            signature=policy_signature(policy.input_size),
            input_example=torch.zeros(2, policy.input_size),
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
            extra_files=[str(policy_file)],
        )
