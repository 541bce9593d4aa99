"""Hindsight Experience Replay over TorchRL's storage: whole episodes in, relabelled transitions out.

TorchRL's own ``HERReplayBuffer`` is not used: in torchrl 0.15 it crashes once its storage wraps, its
default ``achieved_goal_key`` relabels with goals from t..T-1 instead of t+1..T, and with several envs or
fixed-size batches it mixes goals across episodes. Storing each episode as one item of a
``LazyTensorStorage`` (written round-robin by a ``ReplayBuffer``) and relabelling at sampling time keeps
every goal inside its own episode, strictly after its transition (tests/test_her.py checks all of this).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (achieved, desired) -> reward [..., 1]
NEXT_ACHIEVED = ("next", "achieved_goal")
# n-step returns: the factor on the discounted next value, gamma^(m-1) for the m <= n steps a row sums
BOOTSTRAP = ("next", "bootstrap")
# what a training batch needs (the loss's inputs and the relabelled reward's); sampling gathers only these
TRANSITION_KEYS = (
    "observation",
    "desired_goal",
    "action",
    ("next", "observation"),
    NEXT_ACHIEVED,
    ("next", "done"),
    ("next", "terminated"),
)


def relabel(
    episodes: TensorDictBase,
    episode_index: torch.Tensor,
    time_index: torch.Tensor,
    reward_fn: RewardFn,
    relabel_ratio: float,
    generator: torch.Generator | None = None,
    n_step: int = 1,
    gamma: float = 1.0,
) -> TensorDictBase:
    """Transitions (episode_index, time_index) of ``episodes`` [N, T], a ``relabel_ratio`` share of them
    with the goal replaced by an achieved goal of the same episode at a state after the transition
    ("future": states t+1..T, i.e. the next achieved goals of transitions t..T-1); rewards recomputed.

    With ``n_step`` > 1 each row spans the m = min(n_step, T - t) transitions t..t+m-1 of its episode under
    its one goal: its reward is their ``gamma``-discounted sum, its next state the state after the last,
    and ``BOOTSTRAP`` says gamma^(m-1), the factor the loss puts on the target's gamma Q'(s_t+m)."""
    horizon = episodes.shape[1]
    batch = episodes[episode_index, time_index]
    size = episode_index.shape[0]
    future = time_index + (torch.rand(size, generator=generator) * (horizon - time_index)).long()
    hindsight = episodes.get(NEXT_ACHIEVED)[episode_index, future]
    chosen = (torch.rand(size, generator=generator) < relabel_ratio).unsqueeze(-1)
    goal = torch.where(chosen, hindsight, batch.get("desired_goal"))
    batch.set("desired_goal", goal)
    batch.set(("next", "desired_goal"), goal)
    batch.set(("next", "reward"), reward_fn(batch.get(NEXT_ACHIEVED), goal))
    if n_step > 1:
        _n_step_returns(episodes, batch, episode_index, time_index, reward_fn, n_step, gamma)
    return batch


def _n_step_returns(episodes, batch, episode_index, time_index, reward_fn, n_step: int, gamma: float) -> None:
    horizon = episodes.shape[1]
    ahead = time_index.unsqueeze(-1) + torch.arange(n_step)  # [B, n]
    inside = ahead < horizon
    later = ahead.clamp(max=horizon - 1)
    rows = episode_index.unsqueeze(-1)
    goal = batch.get("desired_goal").unsqueeze(1)  # [B, 1, goal]
    rewards = reward_fn(episodes.get(NEXT_ACHIEVED)[rows, later], goal.expand(-1, n_step, -1))  # [B, n, 1]
    discounts = (gamma ** torch.arange(n_step, dtype=rewards.dtype)) * inside
    batch.set(("next", "reward"), (rewards.squeeze(-1) * discounts).sum(-1, keepdim=True))
    last = later[:, -1]
    for key in (("next", "observation"), NEXT_ACHIEVED, ("next", "done"), ("next", "terminated")):
        batch.set(key, episodes.get(key)[episode_index, last])
    steps = inside.sum(-1, keepdim=True).to(rewards.dtype)
    batch.set(BOOTSTRAP, gamma ** (steps - 1))


class HindsightReplayBuffer:
    """Episodes of a fixed horizon in a TorchRL ``ReplayBuffer``; ``sample`` draws relabelled transitions."""

    def __init__(
        self,
        max_transitions: int,
        horizon: int,
        reward_fn: RewardFn,
        relabel_ratio: float = 0.8,
        generator: torch.Generator | None = None,
        n_step: int = 1,
        gamma: float = 1.0,
    ):
        self.horizon, self.reward_fn, self.relabel_ratio = horizon, reward_fn, relabel_ratio
        self.generator, self.n_step, self.gamma = generator, n_step, gamma
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(max(1, max_transitions // horizon)))
        self._stored: TensorDictBase | None = None  # a view [N, T] of the stored episodes' TRANSITION_KEYS

    def __len__(self) -> int:
        """Episodes stored."""
        return len(self.buffer)

    def extend(self, episodes: TensorDictBase) -> None:
        """Add whole episodes, shaped [episodes, horizon]."""
        if episodes.ndim != 2 or episodes.shape[1] != self.horizon:
            raise ValueError(f"expected episodes shaped [n, {self.horizon}], got {list(episodes.shape)}")
        self.buffer.extend(episodes)
        # the storage is allocated once, at its full size, on the first extend: this view stays valid
        self._stored = self.buffer.storage[: len(self)].select(*TRANSITION_KEYS, strict=False)

    def episodes(self) -> TensorDictBase:
        """A copy of the stored episodes, [episodes, horizon], as ``extend`` takes them."""
        return self.buffer.storage[: len(self)].clone()

    def sample(self, batch_size: int) -> TensorDictBase:
        if self._stored is None:
            raise RuntimeError("the replay buffer is empty")
        episode_index = torch.randint(self._stored.shape[0], (batch_size,), generator=self.generator)
        time_index = torch.randint(self.horizon, (batch_size,), generator=self.generator)
        return relabel(
            self._stored,
            episode_index,
            time_index,
            self.reward_fn,
            self.relabel_ratio,
            self.generator,
            self.n_step,
            self.gamma,
        )
