"""The ``demonstrate`` stage: the scripted oracle's episodes, one artefact and one MLflow dataset, for the
train stages that learn from them (Nair et al. 2018)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import mlflow
from mlflow.data.dataset_source import DatasetSource
from mlflow.data.dataset_source_registry import register_dataset_source
from mlflow.data.numpy_dataset import NumpyDataset

from envs import env_class
from lever_flow import stopping, tracking
from lever_flow.agent.loop import demonstration_seeds
from lever_flow.episodes.demonstrations import Demonstrations, record
from lever_flow.workflow import artefacts
from lever_flow.workflow.kinds import Upstream
from lever_flow.workflow.schema import DemonstrateParams

OUTPUT = artefacts.DEMONSTRATIONS
DATASET_NAME = "demonstrations"


class RunArtifactDatasetSource(DatasetSource):
    """A dataset kept as an artefact of an MLflow run, ``runs:/RUN_ID/PATH``: MLflow's own sources take
    paths and URLs, which a tracking server's artefacts (``mlflow-artifacts:/...``) are not."""

    def __init__(self, uri: str):
        self.uri = uri

    @staticmethod
    def _get_source_type() -> str:
        return "mlflow_run_artifact"

    def load(self, dst_path: str | None = None) -> str:
        """Downloads the artefact; returns its local path."""
        return mlflow.artifacts.download_artifacts(artifact_uri=self.uri, dst_path=dst_path)

    @staticmethod
    def _can_resolve(raw_source: Any) -> bool:
        return isinstance(raw_source, str) and raw_source.startswith("runs:/")

    @classmethod
    def _resolve(cls, raw_source: Any) -> RunArtifactDatasetSource:
        return cls(raw_source)

    def to_dict(self) -> dict[str, str]:
        return {"uri": self.uri}

    @classmethod
    def from_dict(cls, source_dict: dict) -> RunArtifactDatasetSource:
        return cls(source_dict["uri"])


register_dataset_source(RunArtifactDatasetSource)  # so that ``mlflow.data.get_source`` reads it back


def demonstrations_dataset(demonstrations: Demonstrations, run_id: str) -> NumpyDataset:
    """The demonstrations as an MLflow dataset: their arrays, [episodes, horizon, ...] by dotted key (the
    schema and profile MLflow shows), from the artefact of run ``run_id``."""
    return mlflow.data.from_numpy(
        demonstrations.arrays(),
        source=RunArtifactDatasetSource(f"runs:/{run_id}/{OUTPUT}"),
        name=DATASET_NAME,
    )


def run_demonstrate_stage(params: DemonstrateParams, upstream: list[Upstream]) -> dict[str, float]:
    """Record the oracle's episodes inside the active MLflow run: the artefact, the dataset, the metrics."""
    task = params.task
    seeds = demonstration_seeds(params.seed, params.demonstrations.episodes)
    demonstrations = record(functools.partial(env_class(params.backend), task), seeds)
    run_id = mlflow.active_run().info.run_id
    with stopping.work_folder() as workdir:
        path = Path(workdir) / Path(OUTPUT).name
        demonstrations.save(path)
        mlflow.log_artifact(str(path), artifact_path=Path(OUTPUT).parent.as_posix())
    mlflow.log_input(demonstrations_dataset(demonstrations, run_id), context=DATASET_NAME)
    metrics = {
        tracking.METRIC_DEMONSTRATE_SUCCESS: demonstrations.success_rate,
        tracking.METRIC_DEMONSTRATE_FINAL_ERROR: float(demonstrations.final_errors.mean()),
        tracking.METRIC_DEMONSTRATE_SECONDS: demonstrations.seconds,
    }
    mlflow.log_metrics(metrics)
    return {tracking.METRIC_DEMONSTRATE_SUCCESS: metrics[tracking.METRIC_DEMONSTRATE_SUCCESS]}
