"""Parallel collection (issue #9): worker processes and Ray actors collect whole episodes, one per row,
with the training policy's latest weights, reproducibly; bad collector settings are refused."""

import copy
import dataclasses

import pytest
import torch
from point_env import PointGoalEnv
from tensordict.nn import TensorDictModule

from lever_flow.agent.agent import make_agent
from lever_flow.agent.collectors import SeededCollector
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.exploration import ExploringPolicy
from lever_flow.agent.goal_env_batch import GoalEnvBatch
from lever_flow.agent.loop import as_episodes, make_collector, train

EPISODES, HORIZON = 4, PointGoalEnv.horizon
# no exploration: the workers' actions must then be exactly what the policy computes
GREEDY = AgentConfig(
    hidden_sizes=(16,),
    episodes_per_cycle=EPISODES,
    episodes_per_epoch=EPISODES,
    noise_eps=0.0,
    random_eps=0.0,
    torch_threads=1,
)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"workers": 0, "backend": "multiprocess"}, "workers=0 must be 1 to 256"),
        ({"backend": "threads"}, "backend='threads' is not one of local, multiprocess, ray, background"),
        ({"workers": 2}, "workers=2 needs backend multiprocess or ray"),
        ({"workers": 2, "backend": "background"}, "workers=2: backend background has one worker process"),
    ],
)
def test_bad_collector_settings_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        CollectorConfig(**settings)


def test_a_cycle_must_split_evenly_over_the_workers():
    assert CollectorConfig(2, "ray").episodes_per_worker(4) == 2
    with pytest.raises(ValueError, match="episodes_per_cycle=2 cannot be split evenly over workers=3"):
        CollectorConfig(3, "multiprocess").episodes_per_worker(2)


@pytest.fixture(scope="module", params=["multiprocess", "ray"])
def parallel(request):
    """A greedy agent on the point env and its collector of 4 episodes on 2 workers of a backend."""
    agent = make_agent(PointGoalEnv(), GREEDY)
    collector = make_collector(PointGoalEnv, agent, CollectorConfig(2, request.param))
    yield agent, collector, iter(collector)
    collector.shutdown()


def batch_of(parallel, seed: int):
    _, collector, batches = parallel
    collector.set_seed(seed)
    return next(batches)


def test_each_row_of_a_batch_is_one_whole_episode(parallel):
    batch = batch_of(parallel, 0)
    traj_ids = batch.get(("collector", "traj_ids")).reshape(EPISODES, HORIZON)
    episodes = as_episodes(batch, HORIZON)  # refuses a batch that is not whole episodes
    assert episodes.shape == (EPISODES, HORIZON)
    assert (traj_ids == traj_ids[:, :1]).all()  # no row mixes two trajectories
    assert torch.equal(episodes["next", "observation"][:, :-1], episodes["observation"][:, 1:])
    goals = episodes["desired_goal"]
    assert torch.equal(goals, goals[:, :1].expand_as(goals))  # one goal per episode...
    assert len({tuple(g.tolist()) for g in goals[:, 0]}) == EPISODES  # ...and four different episodes


def test_workers_act_with_the_latest_policy_weights(parallel):
    agent = parallel[0]
    before = batch_of(parallel, 1)
    with torch.no_grad():  # what a cycle's updates change: the actor and the normalisers' statistics
        for parameter in agent.actor.parameters():
            parameter.add_(torch.randn_like(parameter))
        agent.observation_normalizer.update(torch.randn(50, 2) * 3)
    after = batch_of(parallel, 1)
    with torch.no_grad():
        acted = agent.policy(after["observation"], after["desired_goal"])
    torch.testing.assert_close(after["action"], acted)
    assert not torch.allclose(after["action"][..., 0, :], before["action"][..., 0, :])  # same starts


def test_the_same_seed_gives_the_same_batch(parallel):
    first, other, again = (batch_of(parallel, seed).exclude("collector") for seed in (7, 8, 7))
    assert (first == again).all()
    assert not torch.equal(first["desired_goal"], other["desired_goal"])


def test_a_seeded_collector_seeds_its_exploration_noise():
    """What Ray actors lack: the same seed repeats the noise, another seed draws other noise."""
    agent = make_agent(PointGoalEnv(), GREEDY)
    random = TensorDictModule(  # random_eps=1: every action is a draw of the exploration noise
        ExploringPolicy(agent.policy, 0.0, 1.0), in_keys=["observation", "desired_goal"], out_keys=["action"]
    )
    collector = SeededCollector(
        GoalEnvBatch(PointGoalEnv, 2),
        random,
        frames_per_batch=2 * HORIZON,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    actions = []
    for seed in (3, 3, 4):
        torch.manual_seed(100 + len(actions))  # the process's stream moved on: the seed must reset it
        collector.set_seed(seed)
        actions.append(next(batches)["action"].clone())
    collector.shutdown()
    assert torch.equal(actions[0], actions[1]) and not torch.equal(actions[0], actions[2])


@pytest.mark.parametrize(
    ("collection", "cycles"), [(CollectorConfig(2, "multiprocess"), 2), (CollectorConfig(1, "background"), 3)]
)
def test_seeded_training_with_worker_processes_is_reproducible(collection, cycles):
    config = dataclasses.replace(GREEDY, noise_eps=0.2, random_eps=0.18, updates_per_cycle=2, test_episodes=2)
    config = dataclasses.replace(config, epochs=1, episodes_per_epoch=cycles * EPISODES, batch_size=32)
    a, b = (train(PointGoalEnv, config, collection=collection, progress=False) for _ in range(2))
    assert a.agent.env_steps == cycles * EPISODES * HORIZON
    for x, y in zip(a.agent.actor.parameters(), b.agent.actor.parameters()):
        assert torch.equal(x, y)


def test_a_background_worker_collects_the_next_cycle_with_the_weights_of_the_last():
    """``background``: while a cycle trains, the worker collects the next one with the weights the
    policy had when the last batch arrived; then it takes the new ones."""
    agent = make_agent(PointGoalEnv(), GREEDY)
    collector = make_collector(PointGoalEnv, agent, CollectorConfig(1, "background"))
    collector.set_seed(0)
    batches = iter(collector)
    first = next(batches)  # the worker now collects the second batch with these weights...
    before = copy.deepcopy(agent.policy)
    with torch.no_grad():  # ...while the training changes them
        for parameter in agent.actor.parameters():
            parameter.add_(torch.randn_like(parameter))
    second, third = next(batches), next(batches)
    collector.shutdown()
    with torch.no_grad():
        torch.testing.assert_close(second["action"], before(second["observation"], second["desired_goal"]))
        torch.testing.assert_close(third["action"], agent.policy(third["observation"], third["desired_goal"]))
    for batch in (first, second, third):
        episodes = as_episodes(batch, HORIZON)
        assert torch.equal(episodes["next", "observation"][:, :-1], episodes["observation"][:, 1:])
    starts = {
        tuple(b["desired_goal"][i, 0].tolist()) for b in (first, second, third) for i in range(EPISODES)
    }
    assert len(starts) == 3 * EPISODES  # every episode a new one
