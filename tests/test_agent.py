"""The DDPG + HER agent: its pieces behave as the paper's, it learns a tiny goal env in seconds, its
policy artefact exports, and a checkpoint resumes training exactly."""

import contextlib
import dataclasses
import resource
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from point_env import PointGoalEnv
from tensordict import TensorDict
from tiny import LEARNS

from envs.task import REWARD_RANGE
from lever_flow.agent import exploration
from lever_flow.agent.agent import make_agent
from lever_flow.agent.checkpoint import (
    CheckpointError,
    checkpoint_state,
    fine_tune_agent,
    load_agent,
    save_checkpoint,
)
from lever_flow.agent.config import AgentConfig
from lever_flow.agent.loop import evaluate, train
from lever_flow.agent.loss import target_clip
from lever_flow.agent.normalizer import Normalizer

TINY = LEARNS


def test_defaults_are_the_papers():
    c = AgentConfig()
    assert (c.lr_actor, c.lr_critic, c.gamma, c.action_l2, c.noise_eps, c.random_eps) == (
        1e-3,
        1e-3,
        0.98,
        1.0,
        0.2,
        0.18,
    )
    assert (c.replay_k, c.relabel_ratio, c.batch_size, c.hidden_sizes) == (4, 0.8, 256, (256, 256, 256))
    assert (c.polyak, c.buffer_size, c.updates_per_cycle, c.episodes_per_cycle) == (0.95, 1_000_000, 40, 2)
    assert (c.epochs, c.episodes_per_epoch, c.test_episodes, c.norm_clip) == (50, 30, 10, 5.0)
    assert target_clip(c.gamma, REWARD_RANGE) == pytest.approx((-50.0, 0.0))
    with pytest.raises(ValueError, match="episodes_per_epoch=31"):
        AgentConfig(episodes_per_epoch=31)


def test_networks_have_the_papers_shapes_and_read_the_goal_separately():
    agent = make_agent(_lever_like_env(), AgentConfig())
    actor = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)]
    critic = [m for m in agent.critic.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in actor] == [(20, 256), (256, 256), (256, 256), (256, 4)]
    assert [(m.in_features, m.out_features) for m in critic] == [(24, 256), (256, 256), (256, 256), (256, 1)]
    observation = torch.zeros(1, 19)
    a = agent.policy(observation, torch.tensor([[0.5]]))
    b = agent.policy(observation, torch.tensor([[-0.5]]))
    assert not torch.allclose(a, b), "the goal input changes the action"


def test_networks_start_as_the_her_reference_codes_glorot_uniform_weights_and_zero_biases():
    agent = make_agent(_lever_like_env(), AgentConfig())
    for network in (agent.actor, agent.critic):
        for layer in (m for m in network.net if isinstance(m, torch.nn.Linear)):
            bound = (6 / (layer.in_features + layer.out_features)) ** 0.5
            assert torch.all(layer.bias == 0)
            assert float(layer.weight.abs().max()) <= bound
            # uniform on [-bound, bound]; PyTorch's default would be ~0.6 of this for the hidden layers
            assert float(layer.weight.std()) == pytest.approx(bound / 3**0.5, rel=0.15)


def _lever_like_env():
    from envs.pybullet_sim import LeverPyBulletEnv

    return LeverPyBulletEnv()


def test_normalizer_tracks_mean_and_std_and_clips():
    norm = Normalizer(2, clip=5.0, eps=0.01)
    data = torch.randn(10_000, 2) * torch.tensor([2.0, 0.001]) + torch.tensor([3.0, -1.0])
    norm.update(data[:5000])
    norm.update(data[5000:])
    assert norm.mean.tolist() == pytest.approx([3.0, -1.0], abs=0.1)
    assert norm.std[0].item() == pytest.approx(2.0, rel=0.05)
    assert norm.std[1].item() == pytest.approx(0.01)  # the floor
    assert norm(torch.tensor([[1000.0, -1.0]]))[0].tolist() == pytest.approx([5.0, 0.0], abs=0.01)


def test_exploration_mixes_gaussian_noise_and_random_actions_at_the_papers_rates():
    torch.manual_seed(0)
    n = 100_000

    def explore(noise_eps, random_eps, base=0.5):
        return exploration.explore(torch.full((n, 4), base), noise_eps, random_eps)

    random_only = explore(0.0, 0.18)
    replaced = (random_only != 0.5).all(-1)  # a random action replaces all four entries
    assert replaced.float().mean().item() == pytest.approx(0.18, abs=0.005)
    assert (
        random_only[replaced].min() >= -1 and random_only[replaced].mean().abs() < 0.01
    )  # uniform in [-1, 1]
    assert explore(0.2, 0.0).max() <= 1.0  # clipped to the action box
    assert explore(0.2, 0.0, base=0.0).std().item() == pytest.approx(0.2, abs=0.005)
    mixed = explore(0.2, 0.18)
    assert mixed.min() >= -1 and mixed.max() <= 1


@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_loss_clips_the_target_and_penalises_large_actions(algorithm):
    agent = make_agent(PointGoalEnv(), dataclasses.replace(TINY, algorithm=algorithm))
    value_loss = agent.loss.loss_value if algorithm == "ddpg" else agent.loss.value_loss
    actor_loss = agent.loss.loss_actor if algorithm == "ddpg" else agent.loss.actor_loss
    _, info = value_loss(_batch(agent, reward=5.0))  # impossible reward: unclipped targets would be > 0
    assert info["target_value"].max().item() == 0.0
    _, info = value_loss(_batch(agent, reward=-1000.0))
    assert info["target_value"].min().item() == pytest.approx(-50.0)
    with_penalty, _ = actor_loss(_batch(agent))
    agent.loss.action_l2 = (0.0, 0.0)
    without, _ = actor_loss(_batch(agent))
    actions = agent.actor(_batch(agent)["observation"], _batch(agent)["desired_goal"])
    assert (with_penalty - without).item() == pytest.approx(actions.square().mean().item(), rel=1e-4)
    agent.loss.action_l2 = (1.0, 0.0)  # gripper_action_l2=0
    joints_only, _ = actor_loss(_batch(agent))  # the gripper command's sign is all that acts
    penalty = actions[:, :1].square().sum(-1).mean().item() / 2  # the point env: x, and 'gripper' y
    assert (joints_only - without).item() == pytest.approx(penalty, rel=1e-4)


def test_the_ddpg_losses_equal_torchrls_plus_the_penalty_and_move_the_right_networks():
    """Our DDPG losses call the networks directly; TorchRL's own path through its wrappers must agree."""
    from torchrl.objectives import DDPGLoss

    agent = make_agent(PointGoalEnv(), TINY)
    for p in agent.loss.target_value_network_params.values(True, True):  # targets unlike the networks
        p.data.add_(0.1)
    batch = _batch(agent, reward=-1.0)
    ours, info = agent.loss.loss_value(batch.clone())
    torchrls, torchrl_info = DDPGLoss.loss_value(agent.loss, batch.clone())
    assert ours.item() == pytest.approx(torchrls.item(), rel=1e-5)
    assert torch.allclose(info["target_value"], torchrl_info["target_value"], atol=1e-6)
    penalty = agent.actor(batch["observation"], batch["desired_goal"]).square().mean()
    actor_loss, _ = agent.loss.loss_actor(batch.clone())
    torchrl_actor_loss, _ = DDPGLoss.loss_actor(agent.loss, batch.clone())
    assert actor_loss.item() == pytest.approx(torchrl_actor_loss.item() + penalty.item(), rel=1e-5)
    actor_loss.backward()  # the actor's loss moves the actor, never the critic
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is not None for p in agent.actor.parameters())
    ours.backward()
    assert all(p.grad is not None for p in agent.critic.parameters())


def test_the_ddpg_targets_follow_the_soft_update_and_a_checkpoint_load(tmp_path):
    """Our target networks hold the loss's target parameters themselves: what ``SoftUpdate`` and
    ``load_state_dict`` write there, the targets compute with (TorchRL's path swaps them in each time)."""
    from torchrl.objectives import DDPGLoss

    def targets(agent):
        batch = _batch(agent, reward=-1.0)
        ours = agent.loss.loss_value(batch.clone())[1]["target_value"]
        return ours, DDPGLoss.loss_value(agent.loss, batch.clone())[1]["target_value"]

    agent = make_agent(PointGoalEnv(), TINY)
    before, _ = targets(agent)
    with torch.no_grad():
        for p in agent.loss.parameters():
            p.add_(0.5)
    agent.target_updater.step()
    ours, torchrls = targets(agent)
    assert not torch.allclose(ours, before) and torch.allclose(ours, torchrls, atol=1e-6)
    save_checkpoint(agent, tmp_path / "checkpoint.pt")
    loaded = load_agent(tmp_path / "checkpoint.pt", PointGoalEnv())
    assert torch.allclose(targets(loaded)[0], ours, atol=1e-6)


def _batch(agent, reward=-1.0, n=32):
    g = torch.Generator().manual_seed(0)
    rand = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    return TensorDict(
        {
            "observation": rand(n, 2),
            "desired_goal": rand(n, 2),
            "action": rand(n, 2) * 2 - 1,
            "next": {
                "observation": rand(n, 2),
                "desired_goal": rand(n, 2),
                "reward": torch.full((n, 1), reward),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        batch_size=[n],
    )


@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_learns_the_tiny_goal_env_within_seconds(algorithm):
    result = train(PointGoalEnv, dataclasses.replace(TINY, algorithm=algorithm), progress=False)
    assert result.history[-1].success_rate >= 0.9, [m.success_rate for m in result.history]
    assert result.history[0].success_rate < 0.5  # it was learnt, not given


def test_a_seeded_training_learns_the_same_weights_with_one_torch_thread_or_two():
    # the paper's networks and batch, the sizes at which torch splits its kernels across threads: so the
    # training may take fewer threads while the cores are shared (lever_flow/threads.py) and still repeat
    # (two cycles of ten updates: the second collects with the updated weights)
    config = dataclasses.replace(
        TINY,
        hidden_sizes=(256, 256, 256),
        batch_size=256,
        epochs=1,
        episodes_per_epoch=4,
        updates_per_cycle=10,
        test_episodes=1,
        adapt_threads=False,
    )
    trained = []
    for threads in (1, 2):
        agent = train(PointGoalEnv, dataclasses.replace(config, torch_threads=threads), progress=False).agent
        trained.append([p.detach().clone() for p in [*agent.actor.parameters(), *agent.critic.parameters()]])
    assert all(torch.equal(one, two) for one, two in zip(*trained))


def test_evaluation_side_by_side_scores_each_seed_as_alone():
    def along_x_only(observation, goal):  # reaches the goals level with the start, misses the others
        x = ((goal - observation)[..., :1] / PointGoalEnv.step_size).clamp(-1, 1)
        return torch.cat([x, torch.zeros_like(x)], -1)

    seeds = list(range(20))
    alone = [evaluate(along_x_only, [PointGoalEnv()], [seed]) for seed in seeds]
    assert 0 < sum(alone) < len(seeds)
    assert evaluate(along_x_only, [PointGoalEnv() for _ in range(3)], seeds) == sum(alone) / len(seeds)


def test_training_updates_the_networks_the_policy_acts_with():
    config = dataclasses.replace(TINY, epochs=1)
    agent = make_agent(PointGoalEnv(), config)
    before = [p.detach().clone() for p in agent.policy.actor.parameters()]
    train(PointGoalEnv, config, agent=agent, progress=False)
    assert agent.updates == config.cycles_per_epoch * config.updates_per_cycle
    assert agent.env_steps == config.episodes_per_epoch * PointGoalEnv.horizon
    trained = {p.data_ptr() for p in agent.loss.actor_network_params.values(True, True)}
    assert {p.data_ptr() for p in agent.policy.actor.parameters()} == trained
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.policy.actor.parameters()))
    assert agent.observation_normalizer.count.item() == agent.env_steps


def test_seeded_runs_are_reproducible():
    config = dataclasses.replace(TINY, epochs=2)
    a, b = train(PointGoalEnv, config, progress=False), train(PointGoalEnv, config, progress=False)
    for x, y in zip(a.agent.actor.parameters(), b.agent.actor.parameters()):
        assert torch.equal(x, y)
    c = train(PointGoalEnv, dataclasses.replace(config, seed=1), progress=False)
    assert not torch.equal(next(a.agent.actor.parameters()), next(c.agent.actor.parameters()))


def test_a_checkpoint_resumes_training_exactly(tmp_path):
    config = dataclasses.replace(TINY, epochs=2)
    straight = train(PointGoalEnv, config, progress=False)
    first = train(PointGoalEnv, dataclasses.replace(config, epochs=1), progress=False)
    save_checkpoint(first.agent, tmp_path / "checkpoint.pt", include_replay=True)
    # the straight run's config trains the checkpoint on to its end: the second epoch, exactly
    resumed = train(
        PointGoalEnv, config, agent=load_agent(tmp_path / "checkpoint.pt", PointGoalEnv()), progress=False
    )
    assert [m.epoch for m in resumed.history] == [2]
    assert resumed.agent.epoch == 2 and resumed.agent.updates == straight.agent.updates
    for x, y in zip(straight.agent.loss.parameters(), resumed.agent.loss.parameters()):
        assert torch.equal(x, y)
    assert resumed.history[-1].success_rate == straight.history[-1].success_rate
    save_checkpoint(resumed.agent, tmp_path / "checkpoint.pt")
    assert (
        load_agent(tmp_path / "checkpoint.pt", PointGoalEnv()).config.epochs == 2
    )  # what the run was trained to
    # a run at its epochs already trains no further
    done = train(
        PointGoalEnv, config, agent=load_agent(tmp_path / "checkpoint.pt", PointGoalEnv()), progress=False
    )
    assert done.history == [] and done.agent.updates == straight.agent.updates


def test_a_save_interrupted_while_writing_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    agent = make_agent(PointGoalEnv(), TINY)
    save_checkpoint(agent, tmp_path / "agent.pt")
    agent.epoch = 7

    def interrupted(self, data):  # Ctrl-C with half the file written
        with open(self, "wb") as file:
            file.write(bytes(data)[: len(data) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_bytes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(agent, tmp_path / "agent.pt")
    monkeypatch.undo()
    assert load_agent(tmp_path / "agent.pt", PointGoalEnv()).epoch == 0  # the previous checkpoint, whole
    assert [p.name for p in tmp_path.iterdir()] == ["agent.pt"]  # and nothing half-written beside it


@contextlib.contextmanager
def files_limited_to(size: int):
    """The kernel's own limit on file size (RLIMIT_FSIZE): writes past it fail as on a full disk."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past it fails instead of killing
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


def test_a_checkpoint_that_does_not_fit_on_the_disk_is_an_os_error_naming_it(tmp_path):
    agent = make_agent(PointGoalEnv(), TINY)
    save_checkpoint(agent, tmp_path / "agent.pt")
    agent.epoch = 7
    with files_limited_to(1000), pytest.raises(OSError, match="cannot write the checkpoint") as raised:
        save_checkpoint(agent, tmp_path / "agent.pt")
    assert raised.value.filename == str(tmp_path / "agent.pt")
    assert load_agent(tmp_path / "agent.pt", PointGoalEnv()).epoch == 0  # the previous checkpoint, whole
    assert [p.name for p in tmp_path.iterdir()] == ["agent.pt"]


def test_training_on_refuses_a_config_other_than_the_agents_beyond_epochs_and_threads(tmp_path):
    agent = make_agent(PointGoalEnv(), TINY)
    with pytest.raises(ValueError, match=r"seed=1: the agent was trained with seed=0"):
        train(PointGoalEnv, dataclasses.replace(TINY, seed=1), agent=agent, progress=False)
    with pytest.raises(ValueError, match=r"lr_actor=0.0008: the agent was trained with lr_actor=0.001"):
        train(PointGoalEnv, dataclasses.replace(TINY, lr_actor=8e-4), agent=agent, progress=False)
    assert agent.updates == 0 and agent.config == TINY


def test_the_policy_artefact_maps_the_20_dim_state_and_exports():
    agent = make_agent(_lever_like_env(), AgentConfig())
    agent.observation_normalizer.update(torch.randn(100, 19))
    policy = agent.state_policy()
    state = torch.randn(8, 20)
    expected = agent.policy(state[:, :19], state[:, 19:])
    torch.testing.assert_close(policy(state), expected)
    exported = torch.export.export(policy, (state,))
    torch.testing.assert_close(exported.module()(state), expected)
    assert isinstance(policy, torch.nn.Module) and policy(state).abs().max() <= 1
    np.testing.assert_array_equal(
        policy.policy.observation_normalizer.mean.numpy(), agent.observation_normalizer.mean.numpy()
    )


def test_a_fine_tune_draws_its_upstream_share_of_every_batch_from_the_upstream_replay(tmp_path):
    pretrain = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1), progress=False)
    save_checkpoint(pretrain.agent, tmp_path / "pretrain.pt", include_replay=True)
    save_checkpoint(pretrain.agent, tmp_path / "no_replay.pt")
    state = torch.load(tmp_path / "pretrain.pt", weights_only=True)
    # mark the upstream episodes: no action of the fine-tune's own can be 5
    state["replay"]["action"] = torch.full_like(state["replay"]["action"], 5.0)
    torch.save(state, tmp_path / "pretrain.pt")
    config = dataclasses.replace(TINY, epochs=1, upstream_replay_share=0.25)
    agent = fine_tune_agent(tmp_path / "pretrain.pt", config, PointGoalEnv())
    assert len(agent.upstream_replay) == TINY.episodes_per_epoch  # episodes
    train(PointGoalEnv, config, agent=agent, progress=False)
    assert len(agent.replay) == config.episodes_per_epoch  # its own episodes apart from the upstream's
    batches = agent.sample(6, 128)
    assert batches.shape == (6, 128)
    from_upstream = (batches.get("action")[..., 0] == 5.0).sum(-1)
    assert from_upstream.tolist() == [32] * 6
    with pytest.raises(ValueError, match="no_replay.pt: upstream_replay_share=0.25 needs a checkpoint"):
        fine_tune_agent(tmp_path / "no_replay.pt", config, PointGoalEnv())
    with pytest.raises(ValueError, match="upstream_replay_share=1.0 must be in"):
        AgentConfig(upstream_replay_share=1.0)


def test_a_ddpg_checkpoint_fine_tuned_as_td3_is_refused_in_one_line_naming_the_setting(tmp_path):
    pretrain = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1), progress=False)
    save_checkpoint(pretrain.agent, tmp_path / "ddpg.pt")
    with pytest.raises(CheckpointError, match="ddpg.pt: algorithm=td3: the checkpoint was trained with ddpg"):
        fine_tune_agent(tmp_path / "ddpg.pt", dataclasses.replace(TINY, algorithm="td3"), PointGoalEnv())


def test_a_fine_tune_checkpoint_resumes_exactly_with_its_upstream_replay(tmp_path):
    pretrain = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1), progress=False)
    save_checkpoint(pretrain.agent, tmp_path / "pretrain.pt", include_replay=True)
    config = dataclasses.replace(TINY, epochs=2, lr_actor=8e-4, lr_critic=8e-4, upstream_replay_share=0.5)
    straight = train(
        PointGoalEnv,
        config,
        agent=fine_tune_agent(tmp_path / "pretrain.pt", config, PointGoalEnv()),
        progress=False,
    )
    one = dataclasses.replace(config, epochs=1)
    first = train(
        PointGoalEnv,
        one,
        agent=fine_tune_agent(tmp_path / "pretrain.pt", one, PointGoalEnv()),
        progress=False,
    )
    save_checkpoint(first.agent, tmp_path / "finetune.pt", include_replay=True)
    resumed = train(
        PointGoalEnv, config, agent=load_agent(tmp_path / "finetune.pt", PointGoalEnv()), progress=False
    )
    assert resumed.agent.updates == straight.agent.updates
    for x, y in zip(straight.agent.loss.parameters(), resumed.agent.loss.parameters()):
        assert torch.equal(x, y)


def test_a_checkpoint_at_its_last_epoch_saved_again_keeps_its_replay_for_a_fine_tune_downstream(tmp_path):
    # a train stage stopped after its last epoch's checkpoint and resumed trains nothing more, then saves
    done = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1), progress=False)
    save_checkpoint(done.agent, tmp_path / "stopped.pt", include_replay=True)
    stopped = load_agent(tmp_path / "stopped.pt", PointGoalEnv())
    resumed = train(PointGoalEnv, done.agent.config, agent=stopped, progress=False)
    assert resumed.history == []
    save_checkpoint(resumed.agent, tmp_path / "resumed.pt", include_replay=True)
    config = dataclasses.replace(TINY, upstream_replay_share=0.5)
    fine_tune = fine_tune_agent(tmp_path / "resumed.pt", config, PointGoalEnv())
    assert fine_tune.upstream_replay.episodes().shape == done.agent.replay.episodes().shape


class _Planted:
    """What a hostile checkpoint would carry: an object whose unpickling runs code."""

    def __reduce__(self):
        return (print, ("this ran from a checkpoint",))


def test_a_checkpoint_holding_objects_is_refused_in_one_line_and_runs_nothing(tmp_path, capsys):
    from lever_flow.agent.checkpoint import CheckpointError, read_checkpoint

    path = tmp_path / "agent.pt"
    torch.save({"config": {}, "planted": _Planted()}, path)
    with pytest.raises(CheckpointError, match="holds objects other than tensors and plain values") as refused:
        read_checkpoint(path)
    assert "\n" not in str(refused.value) and str(path) in str(refused.value)
    assert "this ran" not in capsys.readouterr().out


def test_training_that_diverges_stops_in_one_line_before_the_policy_collects_again():
    from lever_flow.agent.agent import TrainingDiverged

    def poison(metrics, agent):  # as an exploding gradient leaves it: the critic's weights are NaN
        with torch.no_grad():
            next(agent.critic.parameters()).fill_(float("nan"))

    config = dataclasses.replace(TINY, epochs=3)
    with pytest.raises(TrainingDiverged, match=r"^training diverged in epoch 2 \(critic_loss nan"):
        train(PointGoalEnv, config, on_epoch=poison, progress=False)


def test_a_checkpoint_whose_config_has_a_setting_the_agent_does_not_know_is_refused_naming_it(tmp_path):
    from lever_flow.agent.checkpoint import CheckpointError

    state = checkpoint_state(make_agent(PointGoalEnv(), TINY))
    state["config"]["grasp_start_probability"] = 0.5  # a task setting: not the agent's
    torch.save(state, tmp_path / "odd.pt")
    with pytest.raises(CheckpointError, match="config has settings the agent does not know: grasp_start"):
        load_agent(tmp_path / "odd.pt", PointGoalEnv())


@pytest.mark.parametrize("saved_as", ["checkpoint", "policy file"])
def test_loading_a_policy_for_inference_acts_as_saved_and_leaves_every_random_generator_as_it_was(
    tmp_path, saved_as
):
    import random

    from lever_flow.agent.checkpoint import load_policy, save_policy

    agent = make_agent(PointGoalEnv(), TINY)
    agent.observation_normalizer.update(torch.randn(50, agent.observation_size) * 3 + 1)  # not the identity
    (save_checkpoint if saved_as == "checkpoint" else save_policy)(agent, tmp_path / "agent.pt")
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    before = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    policy = load_policy(tmp_path / "agent.pt")
    after = torch.get_rng_state(), np.random.get_state()[1], random.getstate()
    assert torch.equal(before[0], after[0]) and np.array_equal(before[1], after[1]) and before[2] == after[2]
    states = torch.randn(8, agent.observation_size + agent.goal_size)
    assert torch.equal(policy(states), agent.state_policy()(states))


def test_a_policy_file_holds_the_policy_alone_and_one_whose_tensors_do_not_fit_it_is_refused(tmp_path):
    from lever_flow.agent.checkpoint import CheckpointError, load_policy, save_policy

    agent = make_agent(PointGoalEnv(), TINY)
    save_policy(agent, tmp_path / "policy.pt")
    save_checkpoint(agent, tmp_path / "agent.pt")
    state = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert not any(k.startswith(("critic", "target")) for k in state["policy"])  # the actor and normalisers
    assert (tmp_path / "policy.pt").stat().st_size < (tmp_path / "agent.pt").stat().st_size / 2
    state["config"]["hidden_sizes"] = [7]
    torch.save(state, tmp_path / "mismatched.pt")
    with pytest.raises(CheckpointError, match=r"mismatched\.pt: its policy does not fit its settings"):
        load_policy(tmp_path / "mismatched.pt")


def _tampered(state: dict, change: str) -> dict:
    """A policy file's contents, changed as a hostile or damaged store might hand them over."""
    state = {**state, "config": dict(state["config"])}
    if change == "empty config":
        state["config"] = {}
    elif change == "config not a mapping":
        state["config"] = [1, 2]
    elif change == "three sizes":
        state["sizes"] = state["sizes"][:3]
    elif change == "negative sizes":
        state["sizes"] = [-19, 1, 4, 100]
    elif change == "string hidden_sizes":
        state["config"]["hidden_sizes"] = "256"
    elif change == "30,000-wide layers":
        state["config"]["hidden_sizes"] = [30_000, 30_000]
    elif change == "weights of other shapes":
        state["policy"] = {k: v[..., :1] if v.ndim else v for k, v in state["policy"].items()}
    return state


@pytest.mark.parametrize(
    ("change", "said"),
    [
        ("empty config", "config.hidden_sizes=None is not a list of sizes"),
        ("config not a mapping", "config is list, not the agent's settings"),
        ("three sizes", "sizes=[20, 1, 4]: expected (observation, goal, action, horizon)"),
        ("negative sizes", "sizes=[-19, 1, 4, 100]: expected (observation, goal, action, horizon)"),
        ("string hidden_sizes", "config.hidden_sizes='256' is not a list of sizes"),
        ("30,000-wide layers", "config: hidden_sizes=(30000, 30000) must be 1 to 4096 units per layer"),
        ("weights of other shapes", "its policy does not fit its settings"),
    ],
)
def test_a_tampered_policy_file_is_refused_naming_the_file_and_what_is_wrong(tmp_path, change, said):
    from lever_flow.agent.checkpoint import CheckpointError, load_policy, save_policy

    agent = make_agent(PointGoalEnv(), dataclasses.replace(TINY, hidden_sizes=(8,)))
    save_policy(agent, tmp_path / "policy.pt")
    state = torch.load(tmp_path / "policy.pt", weights_only=True)
    state["sizes"] = [20, 1, 4, 100] if change == "three sizes" else list(state["sizes"])
    torch.save(_tampered(state, change), tmp_path / "tampered.pt")
    with pytest.raises(CheckpointError) as refused:
        load_policy(tmp_path / "tampered.pt")
    assert str(refused.value).startswith(f"{tmp_path / 'tampered.pt'}: ") and said in str(refused.value)
