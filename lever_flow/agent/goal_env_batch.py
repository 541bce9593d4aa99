"""Several Gymnasium goal envs as one batched TorchRL env, for the collector.

TorchRL's ``GymWrapper`` inside a ``SerialEnv`` converts and validates every field of every env on every
step; for a fixed-horizon goal env we know the layout, so this builds each step's tensordict once from the
stacked numpy arrays (issue #4: collection must cost little beyond the physics).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


class GoalEnvBatch(EnvBase):
    """``n`` goal envs (dict observation with ``GOAL_KEYS``) stepped together; batch size ``[n]``.

    ``set_seed(s)`` makes the next reset of env ``i`` use seed ``s + i``; resets without a pending seed
    continue each env's own random stream.
    """

    def __init__(self, make_env: Callable[[], gym.Env], n: int):
        super().__init__(batch_size=torch.Size([n]))
        self.envs = [make_env() for _ in range(n)]
        spaces = self.envs[0].observation_space
        self.observation_spec = Composite(
            {k: Unbounded(shape=(n, *spaces[k].shape), dtype=torch.float32) for k in GOAL_KEYS}, shape=(n,)
        )
        action = self.envs[0].action_space
        self.action_spec = Bounded(
            torch.as_tensor(action.low).expand(n, -1),
            torch.as_tensor(action.high).expand(n, -1),
            (n, *action.shape),
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, (n, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")},
            shape=(n,),
        )
        self._seeds: list[int | None] = [None] * n

    def _set_seed(self, seed: int | None) -> None:
        self._seeds = [None if seed is None else seed + i for i in range(len(self.envs))]

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(len(self.envs)) if mask is None else mask.reshape(-1).nonzero().flatten().tolist()
        observations = self._last if mask is not None else [None] * len(self.envs)
        for i in which:
            observations[i], _ = self.envs[i].reset(seed=self._seeds[i])
            self._seeds[i] = None
        self._last = observations
        false = torch.zeros(len(self.envs), 1, dtype=torch.bool)
        return self._tensordict(observations, done=false, terminated=false, truncated=false)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").numpy()
        observations, rewards, terminated, truncated = [], [], [], []
        for env, action in zip(self.envs, actions):
            obs, reward, term, trunc, _ = env.step(action)
            observations.append(obs)
            rewards.append(reward)
            terminated.append(term)
            truncated.append(trunc)
        self._last = observations
        terminated = torch.as_tensor(terminated).unsqueeze(-1)
        truncated = torch.as_tensor(truncated).unsqueeze(-1)
        return self._tensordict(
            observations,
            reward=torch.as_tensor(np.asarray(rewards, dtype=np.float32)).unsqueeze(-1),
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
        )

    def _tensordict(self, observations: list[dict], **entries: torch.Tensor) -> TensorDict:
        for key in GOAL_KEYS:
            entries[key] = torch.as_tensor(np.stack([o[key] for o in observations]))
        return TensorDict(entries, batch_size=self.batch_size)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)
