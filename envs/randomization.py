"""Dynamics randomisation: per-episode draws of the lever, servos and sensing (the paper's proposal for
closing its sim-to-real gap). Off by default; ranges are part of the task config."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from envs.params import LEVER_DAMPING, LEVER_FRICTION, LEVER_LENGTH, START_POSE_TOLERANCE

Range = tuple[float, float]
MAX_HOME_POSE_ERROR = 0.2  # rad: beyond it a "home" start is another pose
MAX_JOINT_GAIN_SPREAD = 0.5
MAX_LATENCY = 0.045  # s: within a 50 ms control period
LEVER_COUNT_RAD = 0.0046  # rad per count of the Arduino's 10-bit ADC under the documented calibration


@dataclass(frozen=True)
class DynamicsRandomization:
    """Ranges sampled uniformly, once per episode, when ``enabled``."""

    # workflow files: unknown keys, NaN and infinities are errors
    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    enabled: bool = False
    lever_friction: Range = (0.03, 0.08)  # N·m of Coulomb friction at the lever axis
    lever_damping: Range = (0.005, 0.03)  # N·m·s/rad
    lever_mass_scale: Range = (0.7, 1.5)  # times the stick's and handle's mass
    handle_length: Range = (0.095, 0.105)  # m from the axis to the handle's centre
    actuator_gain_scale: Range = (0.7, 1.3)  # times the arm servos' stiffness (damping stays critical)
    observation_noise: Range = (0.0, 0.003)  # std of Gaussian noise added to each observation entry
    # chance that an episode applies each action one step late. Off by default: the 20-dim state holds no
    # record of the pending action, so a delayed episode is only partly observable, and fine-tuning under
    # a 0.5 chance of delay lost most of what the pretrained policy could do (benchmarks/transfer.py)
    action_delay_probability: float = 0.0
    # the arm a bench gives (envs/reality.py has the facts): each of joints 2-4's stiffness times its own
    # factor in 1 +- this, besides the common scale; each goal position applied this late (s, per episode),
    # +- this jitter a step; this chance that an episode reads the lever in the Arduino ADC's counts
    joint_gain_spread: float = 0.0
    command_latency: Range = (0.0, 0.0)
    latency_jitter: float = 0.0
    lever_count_probability: float = 0.0
    # rad: each of joints 2-4 of a home start off by up to this (uniform), as a deploy's episode starts: the
    # arm's reset stops within START_POSE_TOLERANCE of the pose. A policy trained from the exact pose alone
    # failed the paper's far-lever episode from poses a few mrad off (benchmarks/deploy_gap.py)
    home_pose_error: float = START_POSE_TOLERANCE

    def __post_init__(self):
        for name in (
            "lever_friction",
            "lever_damping",
            "lever_mass_scale",
            "handle_length",
            "actuator_gain_scale",
            "observation_noise",
        ):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"randomization {name}=({low}, {high}) must satisfy 0 <= low <= high")
        if not 0 <= self.home_pose_error <= MAX_HOME_POSE_ERROR:
            raise ValueError(
                f"randomization home_pose_error={self.home_pose_error} is not in "
                f"[0, {MAX_HOME_POSE_ERROR}] rad"
            )
        if not 0 <= self.joint_gain_spread <= MAX_JOINT_GAIN_SPREAD:
            raise ValueError(
                f"randomization joint_gain_spread={self.joint_gain_spread} is not in "
                f"[0, {MAX_JOINT_GAIN_SPREAD}]"
            )
        low, high = self.command_latency
        if not (0 <= low <= high and 0 <= self.latency_jitter and high + self.latency_jitter <= MAX_LATENCY):
            raise ValueError(
                f"randomization command_latency={self.command_latency} with latency_jitter="
                f"{self.latency_jitter}: need 0 <= low <= high and high + jitter <= {MAX_LATENCY} s (whole "
                "steps late are action_delay_probability's)"
            )
        if not 0 <= self.lever_count_probability <= 1:
            raise ValueError(
                f"randomization lever_count_probability={self.lever_count_probability} is not in [0, 1]"
            )
        if not 0 <= self.action_delay_probability <= 1:
            raise ValueError(
                f"randomization action_delay_probability={self.action_delay_probability} is not in [0, 1]"
            )


@dataclass(frozen=True)
class Dynamics:
    """One episode's physical parameters (the nominal model unless randomised)."""

    lever_friction: float = LEVER_FRICTION
    lever_damping: float = LEVER_DAMPING
    lever_mass_scale: float = 1.0
    handle_length: float = LEVER_LENGTH
    actuator_gain_scale: float = 1.0
    observation_noise: float = 0.0
    action_delay: int = 0  # steps
    home_pose_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad added to a home start's joints 2-4
    joint_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)  # joints 2-4's own stiffness factors
    command_latency: float = 0.0  # s a goal position arrives late...
    latency_jitter: float = 0.0  # ... +- this a step
    lever_count: float = 0.0  # rad per count the lever is read in (0: continuously)

    @property
    def changes_physics(self) -> bool:
        """Whether a back-end has to vary its model (the env applies noise, delay and the home pose)."""
        nominal = Dynamics()
        return any(getattr(self, f) != getattr(nominal, f) for f in _PHYSICAL)


_PHYSICAL = (
    "lever_friction",
    "lever_damping",
    "lever_mass_scale",
    "handle_length",
    "actuator_gain_scale",
    "joint_gains",
    "command_latency",
)


def sample_dynamics(rng: np.random.Generator, ranges: DynamicsRandomization) -> Dynamics:
    """One draw from ``ranges`` (the nominal model when randomisation is off)."""
    if not ranges.enabled:
        return Dynamics()
    dynamics = Dynamics(
        lever_friction=float(rng.uniform(*ranges.lever_friction)),
        lever_damping=float(rng.uniform(*ranges.lever_damping)),
        lever_mass_scale=float(rng.uniform(*ranges.lever_mass_scale)),
        handle_length=float(rng.uniform(*ranges.handle_length)),
        actuator_gain_scale=float(rng.uniform(*ranges.actuator_gain_scale)),
        observation_noise=float(rng.uniform(*ranges.observation_noise)),
        action_delay=int(rng.random() < ranges.action_delay_probability),
        home_pose_offset=tuple(float(x) for x in rng.uniform(-1, 1, 3) * ranges.home_pose_error),
    )
    # the bench's arm, drawn only when asked for: the draws above stay those of every run before them
    if ranges.joint_gain_spread:
        spread = rng.uniform(1 - ranges.joint_gain_spread, 1 + ranges.joint_gain_spread, 3)
        dynamics = replace(dynamics, joint_gains=tuple(float(x) for x in spread))
    if ranges.command_latency[1]:
        latency = float(rng.uniform(*ranges.command_latency))
        dynamics = replace(dynamics, command_latency=latency, latency_jitter=ranges.latency_jitter)
    if ranges.lever_count_probability and rng.random() < ranges.lever_count_probability:
        dynamics = replace(dynamics, lever_count=LEVER_COUNT_RAD)
    return dynamics


def jittered_latency(latency: float, jitter: float, rng: np.random.Generator) -> float:
    """One step's command latency (s): ``latency`` +- uniform ``jitter`` (drawn only if there is any)."""
    if not jitter:
        return latency
    return max(float(latency + rng.uniform(-jitter, jitter)), 0.0)
