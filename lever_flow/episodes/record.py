"""One episode as data: what the policy saw and did at every step, saved and loaded as ``.npz``.

Evaluation, deployment, the Rerun recordings and the explain stage all read and write this one format.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from envs.kinematics import heading_to
from envs.lever_env import LeverEnv
from envs.task import (
    ACTION_NAMES,
    START_KINDS,
    STATE_NAMES,
    TaskConfig,
    handle_position,
    success,
)

if TYPE_CHECKING:  # torch only where a policy runs: reading records (`lever-flow runs`, `view`) needs none
    import torch

LEVER_ANGLE = STATE_NAMES.index("lever_angle")
# A failed episode that ends within this many thresholds of its goal is a near miss: the policy got the
# lever there but not precisely enough, rather than going wrong.
NEAR_MISS_THRESHOLDS = 2.0
GOAL_ANGLE = STATE_NAMES.index("goal_angle")
LEVER_BASE = slice(STATE_NAMES.index("lever_x"), STATE_NAMES.index("lever_z") + 1)
EE_MINUS_LEVER = slice(STATE_NAMES.index("ee_minus_lever_x"), STATE_NAMES.index("ee_minus_lever_z") + 1)


# what a saved record holds
RECORD_FIELDS = (
    "states",
    "actions",
    "rewards",
    "end_effector",
    "times",
    "lever_errors",
    "options",
    "threshold",
)


@dataclass
class EpisodeRecord:
    """Per-step arrays of one episode. ``states[t]`` is the 20-dim state (docs/spec.md) the policy saw before
    ``actions[t]``; ``states[-1]`` is the final state, so there is one more state than actions."""

    states: np.ndarray  # (T + 1, 20) float32
    actions: np.ndarray  # (T, 4) float32, as the policy output them (before clipping and scaling)
    rewards: np.ndarray  # (T,) float32
    end_effector: np.ndarray  # (T + 1, 3) end-effector position in the robot base frame, m
    times: np.ndarray  # (T + 1,) s since the episode started (wall clock on hardware)
    # (T + 1,) |lever angle - goal| as the env measured it (its info's lever_angle_error: the angle without
    # the observation noise the states carry under randomisation), rad: what success is judged by
    lever_errors: np.ndarray
    options: dict = field(default_factory=dict)  # the reset options that fixed the initial conditions
    threshold: float = TaskConfig.success_threshold  # rad

    @property
    def errors(self) -> np.ndarray:
        """|lever angle - goal| at every state, rad: success, reaching and near misses all read this."""
        return self.lever_errors

    @property
    def final_error(self) -> float:
        return float(self.errors[-1])

    @property
    def success(self) -> bool:
        """The task's success: within the threshold at the episode's last step."""
        return bool(success(self.final_error, self.threshold))

    @property
    def reached(self) -> bool:
        """Whether the lever was within the threshold of its goal at any step (if not at the last)."""
        return bool(np.any(success(self.errors, self.threshold)))

    @property
    def near_miss(self) -> bool:
        """A failure that ends within ``NEAR_MISS_THRESHOLDS`` thresholds of the goal."""
        return not self.success and self.final_error < NEAR_MISS_THRESHOLDS * self.threshold

    @property
    def initial_conditions(self) -> dict[str, float]:
        """The paper's table: |theta_start - theta_goal| and the end effector's distance to the lever's
        handle at the start."""
        start = self.states[0]
        lever = start[LEVER_BASE].astype(float)
        handle = handle_position(lever, heading_to(lever), float(start[LEVER_ANGLE]))
        return {
            "start_goal_gap": float(abs(start[LEVER_ANGLE] - start[GOAL_ANGLE])),
            "ee_lever_distance": float(np.linalg.norm(self.end_effector[0] - handle)),
        }

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            states=self.states,
            actions=self.actions,
            rewards=self.rewards,
            end_effector=self.end_effector,
            times=self.times,
            options=json.dumps(plain_json(self.options)),
            threshold=self.threshold,
            lever_errors=self.lever_errors,
            state_names=np.array(STATE_NAMES),
            action_names=np.array(ACTION_NAMES),
        )

    @classmethod
    def load(cls, path: str | Path) -> EpisodeRecord:
        """The record ``save`` wrote to ``path`` (arrays only: nothing in it is unpickled); ValueError naming
        the file and what it lacks if it is not one."""
        with np.load(path) as data:
            missing = [name for name in RECORD_FIELDS if name not in data]
            if missing:
                raise ValueError(f"{path}: not an episode record (it has no {', '.join(missing)})")
            return cls(
                states=data["states"],
                actions=data["actions"],
                rewards=data["rewards"],
                end_effector=data["end_effector"],
                times=data["times"],
                options=json.loads(str(data["options"])),
                threshold=float(data["threshold"]),
                lever_errors=data["lever_errors"],
            )


def plain_json(value):
    """Plain JSON values: numpy arrays as lists, numpy scalars as numbers, a NaN float as null."""
    if isinstance(value, dict):
        return {k: plain_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain_json(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def run_episode(
    env: LeverEnv, policy: torch.nn.Module, *, seed: int | None = None, options: dict | None = None
) -> EpisodeRecord:
    """Run ``policy`` (20-dim state -> 4-dim action, e.g. ``StatePolicy``) for one whole episode; a policy
    with a ``history_size`` gets its last actions after the state, as it was trained."""
    import torch

    obs, info = env.reset(seed=seed, options=options)
    states, actions, rewards, end_effector, times, lever_errors = [], [], [], [], [], []
    start = time.perf_counter()

    def observe(obs, info) -> None:
        states.append(np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32))
        end_effector.append(states[-1][EE_MINUS_LEVER] + states[-1][LEVER_BASE])
        times.append(time.perf_counter() - start)
        lever_errors.append(info["lever_angle_error"])

    observe(obs, info)
    remembered = np.zeros(getattr(policy, "history_size", 0), dtype=np.float32)  # its last actions
    done = False
    while not done:
        with torch.no_grad():
            given = np.concatenate([states[-1], remembered])
            action = policy(torch.as_tensor(given).unsqueeze(0))[0].numpy()
        if remembered.size:  # newest first, as it was trained (agent/history.py)
            remembered = np.concatenate([np.clip(action, -1, 1), remembered[: -len(action)]]).astype(
                np.float32
            )
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action.astype(np.float32))
        rewards.append(reward)
        observe(obs, info)
        done = terminated or truncated
    return EpisodeRecord(
        states=np.stack(states),
        actions=np.stack(actions),
        rewards=np.asarray(rewards, dtype=np.float32),
        end_effector=np.stack(end_effector).astype(np.float32),
        times=np.asarray(times),
        # the start kind too when the seed chose it: success from home and from a grasp differ most
        options={
            **(options or {}),
            "start": env.episode.start,
            **({"seed": seed} if seed is not None else {}),
        },
        threshold=env.config.success_threshold,
        lever_errors=np.asarray(lever_errors),
    )


def run_episodes(env: LeverEnv, policy: torch.nn.Module, seeds: list[int]) -> list[EpisodeRecord]:
    """One episode of ``policy`` per seed (initial conditions sampled from the seed)."""
    return [run_episode(env, policy, seed=seed) for seed in seeds]


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """Where a success rate measured as ``successes`` in ``trials`` episodes lies, 95 % (Wilson score
    interval: unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or 1)."""
    from scipy.stats import binomtest  # ~0.3 s to import: only when summarising

    interval = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return float(interval.low), float(interval.high)


def summary(records: list[EpisodeRecord]) -> dict[str, float]:
    """Success rate (with its 95 % interval, ``success_rate_ci95_low`` / ``_high``: 100 episodes measure
    it to about ±0.08) and final-error statistics over ``records``, how the failures failed
    (``reached_rate``: within the threshold at some step; ``near_miss_rate``: failed within
    ``NEAR_MISS_THRESHOLDS`` of it), and the success rate per start kind (``success_rate_home``,
    ``success_rate_grasp``) of the kinds among them."""
    errors = np.array([r.final_error for r in records])
    low, high = wilson_interval(sum(r.success for r in records), len(records))
    out = {
        "success_rate": float(np.mean([r.success for r in records])),
        "success_rate_ci95_low": low,
        "success_rate_ci95_high": high,
        "reached_rate": float(np.mean([r.reached for r in records])),
        "near_miss_rate": float(np.mean([r.near_miss for r in records])),
        "final_error_mean": float(errors.mean()),
        "final_error_median": float(np.median(errors)),
        "final_error_max": float(errors.max()),
    }
    for kind in START_KINDS:
        of_kind = [r.success for r in records if r.options.get("start") == kind]
        if of_kind:
            out[f"success_rate_{kind}"] = float(np.mean(of_kind))
    return out
