"""What a policy remembers: its last actions, appended to what it observes (``AgentConfig.previous_actions``).

A goal position applied late, by latency or a loop that overruns, leaves the arm where the 20-dim state
cannot say why; with the actions it sent last in its input, a policy can tell a late action from a soft
servo. Off (0) by default: the paper's 20-dim state is then the input, as it is of everything that needs no
memory. The env wrapper feeds the actions to training as part of the observation; the policy artefact's
input is the 20-dim state followed by the same actions, newest first (``policy_inputs`` builds it from an
episode).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces


def observation_size(env: gym.Env, count: int) -> int:
    """Entries of ``env``'s observation with its last ``count`` actions appended."""
    return env.observation_space["observation"].shape[0] + count * env.action_space.shape[0]


class PreviousActions(gym.Wrapper):
    """A goal env whose ``observation`` ends with the last ``count`` actions it was given, newest first
    (zeros before the first)."""

    def __init__(self, env: gym.Env, count: int):
        super().__init__(env)
        self.count = count
        size = observation_size(env, count)
        self.observation_space = spaces.Dict(
            {**env.observation_space.spaces, "observation": spaces.Box(-np.inf, np.inf, (size,), np.float32)}
        )
        self._actions = np.zeros((count, env.action_space.shape[0]), dtype=np.float32)

    def reset(self, **kwargs):
        self._actions[:] = 0.0
        observation, info = self.env.reset(**kwargs)
        return self._with_actions(observation), info

    def step(self, action):
        self._actions = np.roll(self._actions, 1, axis=0)
        self._actions[0] = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        observation, *rest = self.env.step(action)
        return self._with_actions(observation), *rest

    def _with_actions(self, observation: dict) -> dict:
        extended = np.concatenate([observation["observation"], self._actions.reshape(-1)])
        return {**observation, "observation": extended.astype(np.float32)}


def env_factory(make_env: Callable[[], gym.Env], count: int) -> Callable[[], gym.Env]:
    """``make_env`` with the last ``count`` actions in its observations (itself when ``count`` is 0)."""
    return make_env if count == 0 else _WithActions(make_env, count)


class _WithActions:
    """A picklable factory (collector workers build their envs from it)."""

    def __init__(self, make_env: Callable[[], gym.Env], count: int):
        self.make_env, self.count = make_env, count

    def __call__(self) -> gym.Env:
        return PreviousActions(self.make_env(), self.count)


def policy_inputs(states: np.ndarray, actions: np.ndarray, count: int) -> np.ndarray:
    """The policy's inputs at each state of an episode: the state, then the ``count`` actions taken before
    it, newest first (zeros before the first). ``states`` [T+1, 20], ``actions`` [T, 4]: [T+1, 20 + 4k]."""
    if count == 0:
        return states
    padded = np.concatenate([np.zeros((count, actions.shape[1]), actions.dtype), actions])
    lags = [padded[count - lag : count - lag + len(states)] for lag in range(1, count + 1)]
    return np.concatenate([states, *lags], axis=1).astype(np.float32)


def episodes_with_actions(episodes, count: int, saved: int = 0):
    """Stored episodes [N, T] (a replay's, as a checkpoint keeps them) whose observations end with the last
    ``saved`` actions, with the last ``count`` instead, as ``PreviousActions`` would have observed them:
    what a fine-tune with a longer memory draws from an upstream replay recorded with a shorter one."""
    actions = episodes.get("action")  # [N, T, A]
    n, horizon, size = actions.shape
    padded = torch.cat([torch.zeros(n, count, size, dtype=actions.dtype), actions], 1)  # [N, count + T, A]

    def lags(first: int) -> list[torch.Tensor]:  # the actions before each step, newest first
        return [padded[:, count + first - lag : count + first - lag + horizon] for lag in range(1, count + 1)]

    out = episodes.clone()
    for key, first in (("observation", 0), (("next", "observation"), 1)):
        own = episodes.get(key)[..., : episodes.get(key).shape[-1] - saved * size]
        out.set(key, torch.cat([own, *lags(first)], -1))
    return out


def with_inputs(state: dict, observation_size: int, added: int) -> dict:
    """A checkpoint's ``state`` with ``added`` inputs after its ``observation_size`` observation entries:
    zero weights in the first layer of every network (actor, critic, their targets), so each computes what
    it computed before; the observation normaliser's new entries start as for actions uniform in [-1, 1]."""

    def widen(weight: torch.Tensor) -> torch.Tensor:
        zeros = torch.zeros(*weight.shape[:-1], added, dtype=weight.dtype)
        return torch.cat([weight[..., :observation_size], zeros, weight[..., observation_size:]], -1)

    loss = {
        key: widen(value) if key.endswith("net.0.weight") else value for key, value in state["loss"].items()
    }
    statistics = dict(state["observation_normalizer"])
    count = statistics["count"]
    for key, value in (("total", 0.0), ("total_squares", float(count) / 3), ("mean", 0.0), ("std", 3**-0.5)):
        statistics[key] = torch.cat(
            [statistics[key], torch.full((added,), value, dtype=statistics[key].dtype)]
        )
    return {**state, "loss": loss, "observation_normalizer": statistics}


def input_names(state_names: tuple[str, ...], action_names: tuple[str, ...], count: int) -> tuple[str, ...]:
    """The names of a policy's inputs, in ``policy_inputs``' order: the state's, then each remembered action
    with its lag (``delta_joint2@t-1`` is the action taken one step before)."""
    return (*state_names, *(f"{a}@t-{lag}" for lag in range(1, count + 1) for a in action_names))


def input_groups(
    state_names: tuple[str, ...], action_names: tuple[str, ...], count: int
) -> dict[str, list[int]]:
    """Each physical feature -> the inputs that carry it: a state entry alone, an action over all its lags
    (``previous_delta_joint2``)."""
    groups = {name: [i] for i, name in enumerate(state_names)}
    for a, action in enumerate(action_names):
        lags = [len(state_names) + lag * len(action_names) + a for lag in range(count)]
        if lags:
            groups[f"previous_{action}"] = lags
    return groups
