"""The batched TorchRL env the collector steps: TorchRL's spec checks, seeding, partial resets."""

import numpy as np
import torch
from point_env import PointGoalEnv
from torchrl.envs.utils import check_env_specs

from lever_flow.agent.goal_env_batch import GoalEnvBatch


def test_it_passes_torchrls_own_spec_check():
    check_env_specs(GoalEnvBatch(PointGoalEnv, 3))


def test_a_seed_gives_env_i_seed_plus_i_on_its_next_reset_only():
    batch = GoalEnvBatch(PointGoalEnv, 3)
    batch.set_seed(10)
    first = batch.reset()
    for i in range(3):
        expected, _ = PointGoalEnv().reset(seed=10 + i)
        assert np.allclose(first["desired_goal"][i].numpy(), expected["desired_goal"])
    again = batch.reset()  # no new seed: each env's stream continues
    assert not torch.allclose(again["desired_goal"], first["desired_goal"])


def test_steps_follow_the_wrapped_envs_and_a_partial_reset_keeps_the_others():
    batch = GoalEnvBatch(PointGoalEnv, 2)
    reference = [PointGoalEnv() for _ in range(2)]
    batch.set_seed(0)
    state = batch.reset()
    for i, env in enumerate(reference):
        env.reset(seed=i)
    actions = torch.tensor([[0.5, -0.5], [-1.0, 1.0]])
    stepped = batch.step(state.set("action", actions))["next"]
    for i, env in enumerate(reference):
        obs, reward, _, truncated, _ = env.step(actions[i].numpy())
        assert np.allclose(stepped["observation"][i].numpy(), obs["observation"])
        assert stepped["reward"][i].item() == reward and stepped["truncated"][i].item() == truncated
    partial = batch.reset(stepped.clone().set("_reset", torch.tensor([[True], [False]])))
    assert not torch.allclose(partial["observation"][0], stepped["observation"][0])
    assert torch.equal(partial["observation"][1], stepped["observation"][1])
