"""The MLflow Model Registry of policies: each train stage's policy becomes a new version of one registered
model, and a deploy says which version it ran (aliases ``deployed`` and ``champion``)."""

from __future__ import annotations

from pathlib import Path

import mlflow

from lever_flow import tracking
from lever_flow.agent.checkpoint import CheckpointError, load_policy
from lever_flow.agent.networks import StatePolicy
from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import WorkflowError

DEPLOYED = "deployed"  # the alias of the version last deployed...
CHAMPION = "champion"  # ...and of the version last deployed that solved every episode
DEPLOY_RUN_TAG = "deploy_run"  # on a version: the run of its last deploy


def register_policy(model_uri: str, name: str, tags: dict[str, str]) -> str:
    """Register the logged policy model ``model_uri`` as a new version of ``name``, with ``tags``, and tag
    the active run with it; the version's number."""
    version = mlflow.register_model(model_uri, name, tags=tags).version
    mlflow.set_tag(tracking.POLICY_VERSION_TAG, f"{name}/{version}")
    return str(version)


def record_deployment(train_run_id: str, solved_every_episode: bool) -> str | None:
    """Say on the active (deploy) run which version of the train run's policy it ran, link that version
    back to it, and move the ``deployed`` alias to it (and ``champion``, if it solved every episode).
    None for a train run whose policy is not registered."""
    registered = mlflow.get_run(train_run_id).data.tags.get(tracking.POLICY_VERSION_TAG)
    if registered is None:
        return None
    name, version = registered.rsplit("/", 1)
    client = mlflow.MlflowClient()
    client.set_model_version_tag(name, version, DEPLOY_RUN_TAG, mlflow.active_run().info.run_id)
    client.set_registered_model_alias(name, DEPLOYED, version)
    if solved_every_episode:
        client.set_registered_model_alias(name, CHAMPION, version)
    mlflow.set_tag(tracking.POLICY_VERSION_TAG, registered)
    return registered


def source_run(model_uri: str) -> str:
    """The train run that logged the policy model ``model_uri``: ``models:/NAME@ALIAS``,
    ``models:/NAME/VERSION``, ``models:/MODEL_ID`` or ``runs:/RUN_ID/policy``. One line if the registry
    cannot be reached or knows no such model."""
    client = mlflow.MlflowClient()
    try:
        if model_uri.startswith("runs:/"):
            return client.get_run(model_uri.removeprefix("runs:/").split("/")[0]).info.run_id
        if not model_uri.startswith("models:/"):
            raise WorkflowError(
                f"{model_uri}: expected models:/NAME@ALIAS, models:/NAME/VERSION or runs:/RUN/policy"
            )
        named = model_uri.removeprefix("models:/")
        if named.startswith("m-"):  # a logged model's id
            return client.get_logged_model(named.split("/")[0]).source_run_id
        if "@" in named:
            name, alias = named.split("@", 1)
            return client.get_model_version_by_alias(name, alias).run_id
        name, _, version = named.partition("/")
        return client.get_model_version(name, version).run_id
    except mlflow.exceptions.MlflowException as error:
        raise WorkflowError(f"{model_uri}: {str(error).strip().splitlines()[0]}") from None


def download_failure(error: Exception) -> str:
    """MLflow's download error in one line: the first file that failed and why (its own message lists them
    below a heading that names only the folder)."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    for heading, reason in zip(lines, lines[1:]):
        if heading.startswith("#####"):  # "##### File extra_files/policy.pt #####"
            return f"{heading.strip('# ').removeprefix('File ')}: {reason}"
    return lines[0] if lines else type(error).__name__


def load_registered_policy(model_uri: str, workdir: str, what: str | None = None) -> StatePolicy:
    """The policy of the logged or registered model ``model_uri`` (as ``source_run`` takes it), from the
    policy file it carries, downloaded into ``workdir``; one line naming ``what`` (the model) if it is not
    there or does not load."""
    what = what or model_uri
    try:
        model = Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=workdir))
    except mlflow.exceptions.MlflowException as error:
        raise WorkflowError(f"{what}: {download_failure(error)}") from None
    path = model / artefacts.POLICY_IN_MODEL
    if not path.is_file():
        raise WorkflowError(f"{what}: the model has no {artefacts.POLICY_IN_MODEL}")
    try:
        return load_policy(path)
    except CheckpointError as error:  # damaged, or planted in a shared store
        raise WorkflowError(f"{what}: {error}") from None


def train_run_policy(run_id: str, workdir: str) -> StatePolicy:
    """The policy train run ``run_id`` logged as its MLflow model (what deploy and explain stages run)."""
    uri = f"runs:/{run_id}/{artefacts.POLICY_MODEL}"
    return load_registered_policy(uri, workdir, f"the policy of train run {run_id}")
