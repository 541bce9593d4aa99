"""What a workflow file may say: named stages, each of a kind, with what it needs and its parameters.

A stage's parameters are validated against the same config objects the code runs with (``AgentConfig``,
``TaskConfig``), so a default lives in one place and an unknown key or a wrong type is an error.
"""

from __future__ import annotations

import os
import re
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    ValidationInfo,
    field_validator,
    model_validator,
)

from envs import BACKENDS, check_randomization
from envs.hardware.robot import HardwareConfig
from envs.reality import NOMINAL
from envs.reality import profile as reality_profile
from envs.task import (
    ACTION_SIZE,
    OBSERVATION_SIZE,
    PAPER_TEST_EPISODES,
    TaskConfig,
    sample_episode,
    validate_lever_position,
)
from lever_flow import store
from lever_flow.agent.config import AgentConfig, CollectorConfig, DemonstrationConfig
from lever_flow.explain.config import Masker
from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import KeyedValueError

Backend = Literal[tuple(BACKENDS)]  # the simulators envs/ offers


def _check_randomisation(backend: str, task: TaskConfig) -> None:
    try:
        check_randomization(backend, task.randomization.enabled)
    except ValueError as error:
        raise KeyedValueError(("task", "randomization", "enabled"), str(error)) from None


def _set_elsewhere(params: Any, group: tuple[str, ...], keys: tuple[str, ...], where: str) -> None:
    """Refuse ``keys`` of the parameter group ``group`` of a stage's raw ``params``: they are another
    stage kind's to set (``where``, formatted with the ``key``, says whose), and would change nothing here."""
    for part in group:
        params = params.get(part) if isinstance(params, dict) else None
    for key in keys:
        if isinstance(params, dict) and key in params:
            raise KeyedValueError((*group, key), f"not read by this stage: {where.format(key=key)}")


class DemonstrateParams(BaseModel):
    """A ``demonstrate`` stage: episodes of the scripted oracle (``envs.oracle``), recorded for the train
    stages that need it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    backend: Backend = "pybullet"
    # its ``episodes``: how many are recorded (batch_share and bc_weight are the train stage's agent's)
    demonstrations: DemonstrationConfig = DemonstrationConfig()
    task: TaskConfig = TaskConfig()  # its grasp_start_probability: the share of episodes that start grasping
    seed: Annotated[StrictInt, Field(ge=0)] = 0  # episode i resets with seed demonstration_seeds(seed)[i]

    @model_validator(mode="before")
    @classmethod
    def _only_the_count(cls, params: Any) -> Any:
        where = "the train stage that needs this one sets it (agent.demonstrations.{key})"
        _set_elsewhere(params, ("demonstrations",), ("batch_share", "bc_weight"), where)
        return params

    @model_validator(mode="after")
    def _randomises_where_it_can(self) -> DemonstrateParams:
        _check_randomisation(self.backend, self.task)
        return self


class TrainParams(BaseModel):
    """A ``train`` stage: pretraining, or fine-tuning from the policy of the train stage it needs; with
    the demonstrations of the demonstrate stage it needs, if it needs one."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    backend: Backend = "pybullet"
    agent: AgentConfig = AgentConfig()
    collector: CollectorConfig = CollectorConfig()  # where episodes are collected: this process, or workers
    task: TaskConfig = TaskConfig()
    # held-out seeded episodes scored after training
    eval_episodes: Annotated[StrictInt, Field(ge=1, le=10_000)] = 100
    # the registered model (MLflow's Model Registry) whose new version the stage's policy becomes
    registered_model: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,100}$")] = artefacts.REGISTERED_MODEL

    @field_validator("collector")
    @classmethod
    def _splits_a_cycle(cls, collector: CollectorConfig, info: ValidationInfo) -> CollectorConfig:
        if "agent" in info.data:  # else the agent's own error is reported
            collector.episodes_per_worker(info.data["agent"].episodes_per_cycle)
        return collector

    @model_validator(mode="before")
    @classmethod
    def _not_the_count(cls, params: Any) -> Any:
        where = "the demonstrate stage it needs records them (its demonstrations.episodes)"
        _set_elsewhere(params, ("agent", "demonstrations"), ("episodes",), where)
        return params

    @model_validator(mode="after")
    def _randomises_where_it_can(self) -> TrainParams:
        _check_randomisation(self.backend, self.task)
        return self

    @field_validator("agent")
    @classmethod
    def _fits_the_machine(cls, agent: AgentConfig) -> AgentConfig:
        _check_threads(agent.torch_threads, ("torch_threads",))
        # the replay's storage is allocated whole: observation and next observation, goals, action, flags
        row = 4 * (2 * (OBSERVATION_SIZE + agent.previous_actions * ACTION_SIZE) + 4 + ACTION_SIZE + 3)
        needed, memory = agent.buffer_size * row, _memory_bytes()
        if memory and needed > memory / 2:
            raise KeyedValueError(
                ("buffer_size",),
                f"buffer_size={agent.buffer_size:,} transitions take {needed / 2**30:.1f} GiB, more than "
                f"half of this machine's {memory / 2**30:.1f} GiB",
            )
        return agent


class DeployParams(BaseModel):
    """A ``deploy`` stage: the upstream train stage's policy on the real arm, or on its emulator."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    emulate: bool = True  # start `lever-flow emulate` and deploy on it instead of the arm
    # reset options of each episode (see envs.task.RESET_OPTIONS); without lever_position, the
    # hardware's measured one
    episodes: list[dict[str, Any]] = Field(default_factory=lambda: [dict(e) for e in PAPER_TEST_EPISODES])
    task: TaskConfig = TaskConfig()
    hardware: HardwareConfig = HardwareConfig()
    # faults the emulator injects (`lever-flow emulate --fault`), to see what a deploy does with them
    emulator_faults: list[str] = []
    # the arm the emulator is (envs/reality.py): another than the model the policy was trained on
    emulator_reality: str = NOMINAL.name

    @field_validator("emulator_reality")
    @classmethod
    def _reality(cls, name: str) -> str:
        return reality_profile(name).name

    @field_validator("emulator_faults")
    @classmethod
    def _faults(cls, faults: list[str]) -> list[str]:
        if faults:  # the emulator's module loads MuJoCo: only when there is a fault to check
            from envs.emulator.server import Fault

            for fault in faults:
                Fault.parse(fault)
        return faults

    @field_validator("episodes")
    @classmethod
    def _episodes(cls, episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
        if not episodes:
            raise ValueError("at least one episode")
        for i, options in enumerate(episodes):
            try:
                sample_episode(np.random.default_rng(0), TaskConfig(), options)
            except ValueError as error:
                raise ValueError(f"episode {i}: {error}") from None
        return episodes

    @field_validator("hardware")
    @classmethod
    def _reachable(cls, hardware: HardwareConfig) -> HardwareConfig:
        validate_lever_position(hardware.lever_position)  # episodes without their own stand there
        return hardware

    @model_validator(mode="after")
    def _consistent(self) -> DeployParams:
        if self.task.randomization.enabled:
            raise ValueError("task.randomization cannot be enabled: the real world is not randomised")
        if self.emulator_faults and not self.emulate:
            raise ValueError("emulator_faults need emulate: true (the real arm's faults are its own)")
        try:
            self.hardware.check_control_period(self.task.control_period)
        except ValueError as error:
            raise ValueError(f"hardware: {error}") from None
        if self.task.action_scale > self.hardware.max_step:  # the safety clamp must not reshape the policy
            raise ValueError(
                f"task.action_scale={self.task.action_scale} rad is more than hardware.max_step="
                f"{self.hardware.max_step} rad: the arm would clip every step past it (lower action_scale, "
                "or raise max_step)"
            )
        return self


class SecondEstimatorParams(BaseModel):
    """shap's model-agnostic PermutationExplainer, run beside DeepExplainer on the same background."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    masker: Masker = "independent"
    # model evaluations per explained step; background rows each evaluation averages (the bounds: 40 and
    # 100 times the defaults, minutes of CPU where the defaults take seconds)
    max_evals: Annotated[StrictInt, Field(ge=50, le=20_000)] = 500
    background_samples: Annotated[StrictInt, Field(ge=1, le=10_000)] = 100
    seed: Annotated[StrictInt, Field(ge=0)] = 0  # numpy's seeds are not negative


class ExplainParams(BaseModel):
    """An ``explain`` stage: SHAP attributions of the deployed policy over one of the deploy episodes."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    explained_episode: Annotated[StrictInt, Field(ge=0)] = 0  # the paper explained its first episode
    background_episodes: list[Annotated[StrictInt, Field(ge=0)]] | None = None  # None: all the other episodes
    second_estimator: SecondEstimatorParams = SecondEstimatorParams()
    top_k: Annotated[StrictInt, Field(ge=1, le=100)] = 6  # features labelled in the force plots
    # DeepExplainer runs one small backward pass per step and action: on a busy machine a second torch
    # thread mostly waits (benchmarks/explain_speed.py measures both)
    torch_threads: Annotated[StrictInt, Field(ge=1)] = 1

    @field_validator("torch_threads")
    @classmethod
    def _at_most_the_cores(cls, threads: int) -> int:
        _check_threads(threads, ())
        return threads

    @model_validator(mode="after")
    def _background_is_not_explained(self) -> ExplainParams:
        if self.background_episodes is not None:
            if not self.background_episodes:
                raise ValueError("background_episodes is empty")
            if self.explained_episode in self.background_episodes:
                raise ValueError(f"episode {self.explained_episode} is both explained and in the background")
        return self


class Stage(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: str  # one of kinds.KINDS (the loader checks it: the registry is built on this module)
    needs: list[str] = []
    params: dict[str, Any] = {}

    @field_validator("params", mode="before")
    @classmethod
    def _empty_is_none(cls, params: Any) -> Any:
        return {} if params is None else params  # an empty ``params:`` in YAML


def _check_threads(threads: int, key: tuple[str, ...]) -> None:
    """More torch threads than cores only wait on each other (and 100,000 fail to start)."""
    cores = os.cpu_count() or 1
    if threads > cores:
        raise KeyedValueError(key, f"torch_threads={threads} is more than this machine's {cores} cores")


def _memory_bytes() -> int | None:
    """This machine's physical memory (None where it cannot tell)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


NAME_LENGTH = 100
STAGE_NAME = re.compile(r"[A-Za-z0-9_.-]+")


class Workflow(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    # the MLflow experiment's name; a stage's is its runs' and goes into MLflow's search filters: letters,
    # digits and - _ . only, and short enough for MLflow (names and tags of at most 500 characters)
    name: Annotated[str, Field(min_length=1, max_length=NAME_LENGTH)]
    description: Annotated[str, Field(max_length=5000)] = ""
    stages: Annotated[dict[str, Stage], Field(min_length=1)]

    @field_validator("name")
    @classmethod
    def _experiment_name(cls, name: str) -> str:
        if not store.EXPERIMENT_NAME.fullmatch(name):
            raise ValueError(
                f"workflow name {name[:40]!r} must be letters, digits, '-', '_' or '.', starting with a "
                "letter or a digit"
            )
        if name in store.RESERVED_EXPERIMENTS:
            raise ValueError(f"workflow name {name!r} is an experiment lever-flow keeps for its own runs")
        return name

    @field_validator("stages")
    @classmethod
    def _stage_names(cls, stages: dict[str, Stage]) -> dict[str, Stage]:
        for name in stages:
            if not STAGE_NAME.fullmatch(name) or len(name) > NAME_LENGTH:
                raise KeyedValueError(
                    (name,),
                    f"stage name {name[:40]!r} must be 1 to {NAME_LENGTH} letters, digits, '-', '_' or '.'",
                )
        return stages

    @model_validator(mode="after")
    def _graph(self) -> Workflow:
        for name, stage in self.stages.items():
            for need in stage.needs:
                if need not in self.stages:
                    raise KeyedValueError(
                        ("stages", name, "needs"), f"stage {name!r} needs unknown stage {need!r}"
                    )
        self.order()  # raises on a cycle
        return self

    def order(self) -> list[str]:
        """Stage names, each after everything it needs (file order where free)."""
        done: list[str] = []
        visiting: list[str] = []

        def visit(name: str) -> None:
            if name in done:
                return
            if name in visiting:
                cycle = " -> ".join([*visiting[visiting.index(name) :], name])
                # the needs that close the cycle: those of the stage being visited
                raise KeyedValueError(("stages", visiting[-1], "needs"), f"stages form a cycle: {cycle}")
            visiting.append(name)
            for need in self.stages[name].needs:
                visit(need)
            visiting.pop()
            done.append(name)

        for name in self.stages:
            visit(name)
        return done
