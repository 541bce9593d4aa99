"""The stage kinds a workflow can use: what parameters each takes, what runs it, what it hands downstream,
which of its parameters a sweep sets, and what the loader checks against the stages it needs.

A kind's runner is imported when a stage of that kind runs, not before: the loader and the CLI's listings
stay light. Adding a kind takes an entry here and the files ``docs/extending.md`` lists.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel

from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import KeyedValueError, WorkflowError
from lever_flow.workflow.schema import DemonstrateParams, DeployParams, ExplainParams, TrainParams


@dataclass(frozen=True)
class Upstream:
    """A finished stage a stage needs: its name and kind, and the MLflow run holding its results."""

    stage: str
    kind: str
    run_id: str


# runner(params, upstream) runs inside the stage's active MLflow run and returns its headline metrics
StageRunner = Callable[[BaseModel, list[Upstream]], dict[str, float]]
# check(params, needed) at load time, needed = {stage: (kind, params)} of the stages it needs, in order:
# a KeyedValueError whose key is a path inside the stage's params, refused before any stage runs
NeedsCheck = Callable[[BaseModel, dict[str, tuple[str, BaseModel]]], None]


@dataclass(frozen=True)
class StageKind:
    params: type[BaseModel]  # the stage's ``params:`` are validated against this
    runner: str  # "module:function" of the StageRunner
    output: str | None = None  # artefact every finished run of this kind holds for downstream stages
    hardware: bool = False  # always runs, never cached: the world is not a cache
    needs: str | None = None  # the kind of upstream stage it runs on: a stage of this kind must need one
    # the kinds of upstream stage it can use, at most one stage of each (None: it may need any stages)
    uses: tuple[str, ...] | None = None
    seed_keys: tuple[str, ...] = ()  # params a sweep sets to each run's seed (dotted paths)
    # the param that says its torch threads: the engine runs it with them, a sweep sets them to --cpus-per-run
    threads_key: str | None = None
    check: NeedsCheck | None = None

    def torch_threads(self, params: BaseModel) -> int | None:
        """The torch threads a stage with ``params`` runs with (None: the process's number)."""
        if self.threads_key is None:
            return None
        value = params
        for key in self.threads_key.split("."):
            value = getattr(value, key)
        return value

    def load_runner(self) -> StageRunner:
        module, function = self.runner.split(":")
        return getattr(importlib.import_module(module), function)


def _fits_its_demonstrations(train: TrainParams, needed: dict[str, tuple[str, BaseModel]]) -> None:
    """A train stage that needs a demonstrate stage trains on its episodes: of its horizon, and with a
    share of every batch left to its own episodes (and the upstream stage's replay, if it fine-tunes)."""
    kinds = {kind: (stage, params) for stage, (kind, params) in needed.items()}
    if "demonstrate" not in kinds:
        return
    stage, demonstrate = kinds["demonstrate"]
    if train.task.horizon != demonstrate.task.horizon:
        raise KeyedValueError(
            ("task", "horizon"),
            f"horizon={train.task.horizon}, but the demonstrations of stage {stage!r} have "
            f"horizon={demonstrate.task.horizon} (one replay, one horizon)",
        )
    try:
        train.agent.check_demonstration_share(upstream="train" in kinds)
    except ValueError as error:
        raise KeyedValueError(("agent", "demonstrations", "batch_share"), str(error)) from None


def _explains_deployed_episodes(explain: ExplainParams, needed: dict[str, tuple[str, BaseModel]]) -> None:
    """An explain stage's episodes must be among those its deploy stage runs (not found out after the
    workflow's training)."""
    for stage, (kind, deploy) in needed.items():
        if kind != "deploy":
            continue
        count = len(deploy.episodes)
        for key, episodes in (
            ("explained_episode", [explain.explained_episode]),
            ("background_episodes", explain.background_episodes or []),
        ):
            beyond = [i for i in episodes if i >= count]
            if beyond:
                raise KeyedValueError(
                    (key,),
                    f"episode {beyond[0]} is not among the {count} episodes (0-{count - 1}) of deploy "
                    f"stage {stage!r}",
                )


KINDS: dict[str, StageKind] = {
    "demonstrate": StageKind(
        DemonstrateParams,
        "lever_flow.workflow.stages.demonstrate:run_demonstrate_stage",
        artefacts.DEMONSTRATIONS,
        uses=(),  # the oracle needs nothing
        seed_keys=("seed",),  # each seed learns from demonstrations of its own
    ),
    "train": StageKind(
        TrainParams,
        "lever_flow.workflow.stages.train:run_train_stage",
        artefacts.CHECKPOINT,
        uses=("train", "demonstrate"),  # the policy it fine-tunes, the demonstrations it learns from
        seed_keys=("agent.seed",),
        threads_key="agent.torch_threads",
        check=_fits_its_demonstrations,
    ),
    "deploy": StageKind(
        DeployParams,
        "lever_flow.workflow.stages.deploy:run_deploy_stage",
        output=artefacts.DEPLOY_EPISODES,
        hardware=True,
        needs="train",  # the policy it deploys
    ),
    "explain": StageKind(
        ExplainParams,
        "lever_flow.workflow.stages.explain:run_explain_stage",
        f"{artefacts.EXPLAIN_DIR}/{artefacts.SHAP_VALUES}",
        needs="deploy",  # the episodes it explains
        seed_keys=("second_estimator.seed",),
        threads_key="torch_threads",
        check=_explains_deployed_episodes,
    ),
}


def upstream_of_kind(upstream: list[Upstream], kind: str) -> Upstream | None:
    """The first needed stage of ``kind`` (needs are in the order the workflow file lists them)."""
    return next((u for u in upstream if u.kind == kind), None)


def unmet_need(kind: str) -> str:
    """Why a stage of ``kind`` that needs no stage of the kind it runs on cannot run."""
    return f"the {kind} stage needs a {KINDS[kind].needs} stage (add one to its needs)"


def unusable_need(kind: str, need: str, need_kind: str) -> str:
    """Why a stage of ``kind`` cannot need stage ``need`` of ``need_kind`` (``StageKind.uses``)."""
    uses = " and ".join(f"one {k} stage" for k in KINDS[kind].uses) or "no other stage"
    return f"the {kind} stage cannot use {need_kind} stage {need!r} (it can use {uses})"


def needed_upstream(kind: str, upstream: list[Upstream]) -> Upstream:
    """The upstream stage a stage of ``kind`` runs on: the first of the kind ``StageKind.needs`` says."""
    found = upstream_of_kind(upstream, KINDS[kind].needs)
    if found is None:  # the loader refuses such a workflow; a runner called on its own still says why
        raise WorkflowError(unmet_need(kind))
    return found
