"""HER relabelling: goals from the same episode, strictly after the transition, at the right ratio, with
rewards recomputed; sampling survives the storage wrapping; parallel envs never mix episodes."""

import numpy as np
import pytest
import torch
from helpers import T, coded_episodes, exact_match
from point_env import PointGoalEnv

from lever_flow.agent.agent import reward_fn_of
from lever_flow.agent.her import HindsightReplayBuffer
from lever_flow.agent.loop import as_episodes


def test_relabelled_goals_come_from_the_same_episode_strictly_after_the_transition():
    buffer = HindsightReplayBuffer(100 * T, T, exact_match, 0.8, torch.Generator().manual_seed(0))
    buffer.extend(coded_episodes(0, 50))
    batch = buffer.sample(20_000)
    episode, time = batch["observation"][:, 0], batch["observation"][:, 1]
    goal = batch["desired_goal"][:, 0]
    relabelled = goal >= 0
    assert torch.equal(batch["next", "desired_goal"], batch["desired_goal"])
    goal_episode, goal_time = torch.div(goal, 1000, rounding_mode="floor"), goal % 1000
    assert torch.equal(goal_episode[relabelled], episode[relabelled])
    assert bool((goal_time[relabelled] >= time[relabelled] + 1).all())
    assert bool((goal_time[relabelled] <= T).all())
    # every future state is used, the last one (T) included
    assert set(goal_time[relabelled].long().tolist()) == set(range(1, T + 1))


def test_relabel_ratio_is_0_8():
    buffer = HindsightReplayBuffer(100 * T, T, exact_match, 0.8, torch.Generator().manual_seed(1))
    buffer.extend(coded_episodes(0, 50))
    relabelled = (buffer.sample(50_000)["desired_goal"] >= 0).float().mean().item()
    assert relabelled == pytest.approx(0.8, abs=0.01)


def test_rewards_agree_with_compute_reward_after_relabelling():
    env = PointGoalEnv()
    buffer = HindsightReplayBuffer(100 * T, T, reward_fn_of(env), 0.8, torch.Generator().manual_seed(2))
    buffer.extend(coded_episodes(0, 20))
    batch = buffer.sample(5000)
    expected = env.compute_reward(batch["next", "achieved_goal"].numpy(), batch["desired_goal"].numpy())
    np.testing.assert_array_equal(batch["next", "reward"][:, 0].numpy(), expected)
    assert (batch["next", "reward"] == 0).any() and (batch["next", "reward"] == -1).any()


def test_sampling_keeps_working_after_the_storage_wraps():
    buffer = HindsightReplayBuffer(3 * T, T, exact_match, 0.8, torch.Generator().manual_seed(3))
    for first in range(0, 12, 2):
        buffer.extend(coded_episodes(first, 2))
    assert len(buffer) == 3
    batch = buffer.sample(3000)
    assert set(batch["observation"][:, 0].long().tolist()) == {9, 10, 11}  # only the newest survive
    relabelled = batch["desired_goal"][:, 0] >= 0
    goal_episode = torch.div(batch["desired_goal"][:, 0], 1000, rounding_mode="floor")
    assert torch.equal(goal_episode[relabelled], batch["observation"][relabelled, 0])


def test_only_whole_episodes_are_accepted():
    buffer = HindsightReplayBuffer(10 * T, T, exact_match)
    with pytest.raises(ValueError, match="episodes shaped"):
        buffer.extend(coded_episodes(0, 2).reshape(-1))
    with pytest.raises(RuntimeError, match="empty"):
        buffer.sample(4)


def test_with_parallel_envs_no_goal_crosses_episodes():
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.collectors import Collector
    from torchrl.envs import GymWrapper, SerialEnv

    class Random(nn.Module):
        def forward(self, observation):
            return torch.rand(observation.shape[:-1] + (2,)) * 2 - 1

    envs = SerialEnv(3, lambda: GymWrapper(PointGoalEnv()))
    policy = TensorDictModule(Random(), in_keys=["observation"], out_keys=["action"])
    horizon = PointGoalEnv.horizon
    collector = Collector(
        envs,
        policy,
        frames_per_batch=3 * 2 * horizon,
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (3, 2 * horizon)
    episodes = as_episodes(batch, horizon)  # [6, T]: each row one env's one episode
    assert episodes.shape == (6, horizon)
    buffer = HindsightReplayBuffer(
        100 * horizon, horizon, reward_fn_of(PointGoalEnv()), 0.8, torch.Generator().manual_seed(4)
    )
    buffer.extend(episodes)
    sample = buffer.sample(2000)
    achieved = episodes["next", "achieved_goal"]  # [6, T, 2]: positions are unique to their episode
    for observation, goal in zip(sample["observation"], sample["desired_goal"]):
        row, t = np.argwhere((episodes["observation"] == observation).all(-1).numpy())[0]
        later = achieved[row, t:]
        same_episode_later = (later == goal).all(-1).any()
        original = (episodes["desired_goal"][row, t] == goal).all()
        assert bool(same_episode_later or original)


def test_collector_batches_that_are_not_whole_episodes_are_refused():
    episodes = coded_episodes(0, 2)
    episodes["next", "done"][0, 4] = True  # an episode that ended early
    with pytest.raises(RuntimeError, match="whole episodes"):
        as_episodes(episodes.reshape(-1), T)
