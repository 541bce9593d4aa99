"""Learning from demonstrations (Nair et al. 2018): the demonstrate stage, the demonstration replay and its
share of every batch, the Q-filtered behaviour cloning, and training without demonstrations unchanged."""

import dataclasses
import functools

import numpy as np
import pytest
import torch
import yaml
from helpers import ROOT, T, assert_refused, client, coded_episodes, exact_match, runs_of
from point_env import PointGoalEnv
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from lever_flow.agent.agent import Agent, make_agent
from lever_flow.agent.checkpoint import load_agent, save_checkpoint
from lever_flow.agent.config import AgentConfig, CollectorConfig, DemonstrationConfig
from lever_flow.agent.her import HindsightReplayBuffer
from lever_flow.agent.loop import as_episodes, make_collector, train
from lever_flow.agent.loss import DEMONSTRATION, HERDDPGLoss, HERTD3Loss

TINY = AgentConfig(
    hidden_sizes=(32, 32),
    batch_size=64,
    epochs=1,
    episodes_per_epoch=4,
    updates_per_cycle=10,
    test_episodes=4,
    torch_threads=1,
)
MARK = 5.0  # an action no policy outputs (they lie in [-1, 1]): marks the demonstrations' transitions


def point_demonstrations(count: int = 6) -> TensorDict:
    """Whole PointGoalEnv episodes [count, horizon] from the collector, their actions marked ``MARK``."""
    config = dataclasses.replace(TINY, episodes_per_cycle=count, episodes_per_epoch=count)
    collector = make_collector(PointGoalEnv, make_agent(PointGoalEnv(), config), CollectorConfig())
    collector.set_seed(123)
    episodes = as_episodes(next(iter(collector)), PointGoalEnv.horizon)
    collector.shutdown()
    return episodes.set("action", torch.full_like(episodes.get("action"), MARK))


def coded_agent(upstream_share: float = 0.0, batch_share: float = 0.25) -> Agent:
    """An agent over test_her's coded episodes (episode ids below 1000 its own, from 1000 the
    demonstrations', from 2000 the upstream's), batches left unnormalised so that the codes can be read."""
    config = dataclasses.replace(
        TINY,
        upstream_replay_share=upstream_share,
        demonstrations=DemonstrationConfig(batch_share=batch_share),
    )
    agent = Agent(config, 2, 1, 2, T, (-1.0, 0.0), exact_match)

    def replay(first_id: int, count: int, size: int) -> HindsightReplayBuffer:
        buffer = HindsightReplayBuffer(size * T, T, exact_match, config.relabel_ratio, agent.replay_generator)
        buffer.extend(coded_episodes(first_id, count))
        return buffer

    agent.replay = replay(0, 20, 100)
    agent.demonstration_replay = replay(1000, 5, 5)
    if upstream_share:
        agent.upstream_replay = replay(2000, 5, 5)
    agent.normalize = lambda batch: batch
    return agent


def test_the_demonstration_buffer_is_never_overwritten():
    demonstrations = point_demonstrations(6)
    # an own replay of 3 episodes, which the 8 collected ones wrap around twice
    config = dataclasses.replace(TINY, epochs=2, buffer_size=3 * PointGoalEnv.horizon)
    agent = make_agent(PointGoalEnv(), config, demonstrations.clone())
    result = train(PointGoalEnv, config, agent=agent, progress=False)
    agent = result.agent
    assert len(agent.demonstration_replay) == 6 and agent.demonstration_replay.buffer.storage.max_size == 6
    kept = agent.demonstration_replay.episodes()
    assert (kept == demonstrations).all()  # every entry as recorded, after 2 epochs of collecting
    assert len(agent.replay) == 3 and not (agent.replay.episodes().get("action") == MARK).any()
    assert agent.episodes == 8  # the collected episodes, none of them in the demonstrations' buffer
    assert all(m.bc_loss is not None and 0 <= m.bc_filter_rate <= 1 for m in result.history)


def test_her_relabels_demonstration_transitions_only_with_goals_of_their_own_episode_after_them():
    agent = coded_agent()
    batch = agent.sample(50, 400).reshape(-1)
    shown = batch.get(DEMONSTRATION)
    episode, time = batch["observation"][:, 0], batch["observation"][:, 1]
    assert bool((episode[shown] >= 1000).all()) and bool((episode[~shown] < 1000).all())
    goal = batch["desired_goal"][:, 0]
    relabelled = shown & (goal >= 0)
    goal_episode, goal_time = torch.div(goal, 1000, rounding_mode="floor"), goal % 1000
    assert torch.equal(goal_episode[relabelled], episode[relabelled])  # their own episode...
    assert bool((goal_time[relabelled] >= time[relabelled] + 1).all())  # ...strictly after the transition
    assert bool((goal_time[relabelled] <= T).all())
    assert set(goal_time[relabelled].long().tolist()) == set(range(1, T + 1))
    # the same relabelling ratio as the rest, and rewards recomputed for the goals
    assert relabelled.sum().item() / shown.sum().item() == pytest.approx(agent.config.relabel_ratio, abs=0.02)
    reward = batch["next", "reward"][:, 0]
    assert torch.equal(reward, -(batch["next", "achieved_goal"][:, 0] != goal).float())


@pytest.mark.parametrize(
    ("upstream_share", "batch_share", "rows"),
    [(0.0, 0.25, (96, 0, 32)), (0.5, 0.25, (32, 64, 32)), (0.3, 0.1, (77, 38, 13))],
)
def test_a_batch_has_exactly_the_configured_share_of_demonstration_rows(upstream_share, batch_share, rows):
    agent = coded_agent(upstream_share, batch_share)
    assert agent.batch_rows(128) == rows
    batches = agent.sample(6, 128)
    assert batches.shape == (6, 128)
    episode = batches["observation"][..., 0]
    own, upstream, shown = rows
    assert ((episode >= 1000) & (episode < 2000)).sum(-1).tolist() == [shown] * 6
    assert (episode >= 2000).sum(-1).tolist() == [upstream] * 6
    assert (episode < 1000).sum(-1).tolist() == [own] * 6
    assert batches.get(DEMONSTRATION).sum(-1).tolist() == [shown] * 6
    assert torch.equal(batches.get(DEMONSTRATION), (episode >= 1000) & (episode < 2000))


class RowActor(nn.Module):
    """pi(s) = tanh(theta[row]): an action of its own per batch row (observation[:, 1] is the row)."""

    def __init__(self, rows: int):
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(rows, 2))

    def forward(self, observation, goal):
        return torch.tanh(self.theta[observation[:, 1].long()])


class KnownCritic(nn.Module):
    """Q(s, a) = -observation[:, 0] ||a - 0.5||^2: where observation[:, 0] is +1 the demonstration's action
    0.5 is the best there is; where it is -1, the worst."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, observation, goal, action):
        return -self.scale * observation[:, :1] * (action - 0.5).square().sum(-1, keepdim=True)


@pytest.mark.parametrize("loss_class", [HERDDPGLoss, HERTD3Loss], ids=["ddpg", "td3"])
def test_the_q_filter_clones_only_where_the_critic_prefers_the_demonstration(loss_class):
    rows = 8
    prefers_demo = torch.tensor([1, 1, -1, -1, 1, -1, 1, -1], dtype=torch.float32)
    shown = torch.tensor([True, True, True, True, True, True, False, False])  # the last two: own rows
    config = dataclasses.replace(TINY, demonstrations=DemonstrationConfig(bc_weight=2.0))
    loss = loss_class(
        TensorDictModule(RowActor(rows), in_keys=["observation", "desired_goal"], out_keys=["action"]),
        TensorDictModule(
            KnownCritic(), in_keys=["observation", "desired_goal", "action"], out_keys=["state_action_value"]
        ),
        config,
        (-1.0, 0.0),
    )
    (theta,) = loss.actor_network_params.values(True, True)  # the parameter the actor's optimiser steps
    with torch.no_grad():
        theta.copy_(torch.linspace(-1, 1, rows * 2).view(rows, 2))  # pi(s) != 0.5 on every row
    observation = torch.stack([prefers_demo, torch.arange(rows, dtype=torch.float32)], -1)
    batch = TensorDict(
        {
            "observation": observation,
            "desired_goal": torch.zeros(rows, 1),
            "action": torch.full((rows, 2), 0.5),  # the demonstrator's
            DEMONSTRATION: shown,
            "next": {
                "observation": observation,
                "desired_goal": torch.zeros(rows, 1),
                "reward": -torch.ones(rows, 1),
                "done": torch.zeros(rows, 1, dtype=torch.bool),
                "terminated": torch.zeros(rows, 1, dtype=torch.bool),
            },
        },
        batch_size=[rows],
    )

    def actor_gradient(batch):
        theta.grad = None
        losses = loss(batch.clone())
        losses["loss_actor"].backward()
        return theta.grad.clone(), losses

    with_cloning, losses = actor_gradient(batch)
    without, plain = actor_gradient(batch.exclude(DEMONSTRATION))
    assert "bc_loss" not in plain.keys()
    cloned = (with_cloning - without).abs().sum(-1) > 0  # the rows the cloning term moved
    passed = shown & (prefers_demo > 0)  # Q(s, a_demo) > Q(s, pi(s)) exactly there
    assert cloned.tolist() == passed.tolist()
    assert losses["bc_filter_rate"].item() == pytest.approx(passed.sum().item() / shown.sum().item())
    pi = torch.tanh(theta.detach())
    expected = ((pi - 0.5).square().sum(-1) * passed).sum() / shown.sum()
    assert losses["bc_loss"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert (losses["loss_actor"] - plain["loss_actor"]).item() == pytest.approx(
        2.0 * expected.item(), rel=1e-5
    )
    expected_gradient = 2.0 * 2 * (pi - 0.5) * (1 - pi.square()) * passed.unsqueeze(-1) / shown.sum()
    torch.testing.assert_close(with_cloning - without, expected_gradient, rtol=1e-4, atol=1e-6)


def test_without_demonstrations_training_is_unchanged():
    # the demonstration settings change nothing without demonstrations: same parameters, same RNG streams
    runs = [
        train(
            PointGoalEnv,
            dataclasses.replace(TINY, demonstrations=DemonstrationConfig(batch_share=share, bc_weight=w)),
            progress=False,
        )
        for share, w in [(0.25, 1.0), (0.5, 7.0)]
    ]
    for x, y in zip(*(run.agent.loss.parameters() for run in runs)):
        assert torch.equal(x, y)
    assert torch.equal(*(run.agent.replay_generator.get_state() for run in runs))
    assert all(m.bc_loss is None and m.bc_filter_rate is None for run in runs for m in run.history)
    # a batch is drawn as before demonstrations existed: own rows, then the upstream's, the same draws
    agent = coded_agent(upstream_share=0.5)
    agent.demonstration_replay = None
    generator = agent.replay_generator
    state = generator.get_state()
    batches, after = agent.sample(3, 64), generator.get_state()
    generator.set_state(state)
    own = agent.replay.sample(3 * 32).reshape(3, 32)
    before = torch.cat([own, agent.upstream_replay.sample(3 * 32).reshape(3, 32)], dim=1)
    assert DEMONSTRATION not in batches.keys() and (batches == before).all()
    assert torch.equal(generator.get_state(), after)  # no other random numbers drawn


def test_a_checkpoint_trained_with_demonstrations_resumes_exactly(tmp_path):
    demonstrations = point_demonstrations(4)
    config = dataclasses.replace(TINY, epochs=2)
    straight = train(
        PointGoalEnv, config, agent=make_agent(PointGoalEnv(), config, demonstrations), progress=False
    )
    one = dataclasses.replace(config, epochs=1)
    first = train(PointGoalEnv, one, agent=make_agent(PointGoalEnv(), one, demonstrations), progress=False)
    save_checkpoint(first.agent, tmp_path / "agent.pt", include_replay=True)
    assert "demonstrations" not in torch.load(tmp_path / "agent.pt", weights_only=True)  # handed over again
    loaded = load_agent(tmp_path / "agent.pt", PointGoalEnv(), demonstrations=demonstrations)
    assert loaded.config.demonstrations == config.demonstrations
    resumed = train(PointGoalEnv, config, agent=loaded, progress=False)
    assert resumed.agent.updates == straight.agent.updates
    for x, y in zip(straight.agent.loss.parameters(), resumed.agent.loss.parameters()):
        assert torch.equal(x, y)
    assert resumed.history[-1].bc_loss == straight.history[-1].bc_loss


def test_demonstrations_are_recorded_as_the_collectors_episodes_and_load_without_pickle(tmp_path):
    from envs import env_class
    from envs.task import TaskConfig
    from lever_flow.episodes.demonstrations import Demonstrations, record

    task = TaskConfig(horizon=10, grasp_start_probability=0.5)
    make_env = functools.partial(env_class("pybullet"), task)
    recorded = record(make_env, [3, 4, 5, 6], progress=False)
    agent = make_agent(make_env(), dataclasses.replace(TINY, episodes_per_cycle=2, episodes_per_epoch=2))
    collector = make_collector(make_env, agent, CollectorConfig())
    collected = as_episodes(next(iter(collector)), 10)
    collector.shutdown()

    def layout(episodes):
        return {key: (value.shape[2:], value.dtype) for key, value in episodes.items(True, True)}

    assert recorded.episodes.shape == (4, 10) and layout(recorded.episodes) == layout(collected)
    assert set(recorded.starts) == {"home", "grasp"}  # these seeds draw both
    done = recorded.episodes.get(("next", "done"))[..., 0]
    assert bool(done[:, -1].all()) and not bool(done[:, :-1].any())  # whole episodes
    path = tmp_path / "episodes.npz"
    recorded.save(path)
    with np.load(path, allow_pickle=False) as data:  # plain arrays: nothing to unpickle
        assert all(data[name].dtype != object for name in data.files)
    loaded = Demonstrations.load(path)
    assert (loaded.episodes == recorded.episodes).all()
    assert loaded.seeds.tolist() == [3, 4, 5, 6] and loaded.starts.tolist() == recorded.starts.tolist()
    np.testing.assert_array_equal(loaded.final_errors, recorded.final_errors)
    np.save(tmp_path / "other.npy", np.zeros(3))
    with pytest.raises(ValueError, match="not a demonstrations file"):
        Demonstrations.load(tmp_path / "other.npy")


# --- the stage in a workflow ---------------------------------------------------------------------------

TINY_AGENT = (
    "{epochs: 1, episodes_per_epoch: 2, updates_per_cycle: 4, test_episodes: 1, batch_size: 32, "
    "hidden_sizes: [32, 32], torch_threads: 1}"
)
WORKFLOW = f"""\
name: demos-tiny
stages:
  demonstrate:
    kind: demonstrate
    params:
      demonstrations: {{episodes: 3}}
      task: {{horizon: 10}}
  pretrain:
    kind: train
    needs: [demonstrate]
    params:
      agent: {TINY_AGENT}
      task: {{horizon: 10}}
      eval_episodes: 1
"""


@pytest.fixture
def engine(tmp_path, monkeypatch, new_store):
    """The engine in-process on a temporary store, and the tiny workflow's file."""
    from lever_flow.workflow import engine

    new_store(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")  # restored afterwards
    (tmp_path / "demos.yaml").write_text(WORKFLOW)
    return engine, tmp_path


def stage_runs(cwd, run_id) -> dict:
    """The latest run of each stage of workflow run ``run_id``, by stage name."""
    children = [r for r in runs_of(cwd) if r.data.tags.get("mlflow.parentRunId") == run_id]
    return {r.data.tags["lever_flow.stage"]: r for r in sorted(children, key=lambda r: r.info.start_time)}


def test_a_demonstrate_stage_is_tracked_with_its_dataset_and_cached_on_a_rerun(engine):
    import mlflow

    from lever_flow.episodes.demonstrations import Demonstrations
    from lever_flow.workflow.loader import load_workflow

    engine, cwd = engine
    uri = f"sqlite:///{cwd / 'mlflow.db'}"
    said = []
    run_id = engine.run_workflow(load_workflow(cwd / "demos.yaml"), tracking_uri=uri, echo=said.append)
    stages = stage_runs(cwd, run_id)
    demonstrate, pretrain = stages["demonstrate"], stages["pretrain"]
    assert demonstrate.info.status == pretrain.info.status == "FINISHED"
    metrics = demonstrate.data.metrics
    assert 0 <= metrics["demonstrate/success_rate"] <= 1 and metrics["demonstrate/seconds"] > 0
    assert metrics["demonstrate/final_error_mean"] > 0
    assert demonstrate.data.params["demonstrate.demonstrations.episodes"] == "3"
    (shown,) = mlflow.get_run(demonstrate.info.run_id).inputs.dataset_inputs
    assert shown.dataset.name == "demonstrations" and {t.key: t.value for t in shown.tags} == {
        "mlflow.data.context": "demonstrations"
    }
    source = mlflow.data.get_source(shown)  # the artefact itself, through MLflow's dataset source
    recorded = Demonstrations.load(source.load(str(cwd)))
    assert recorded.episodes.shape == (3, 10) and len(recorded.seeds) == 3
    assert [a.path for a in client(cwd).list_artifacts(demonstrate.info.run_id, "demonstrations")] == [
        "demonstrations/episodes.npz"
    ]
    # the train stage that needs it: the lineage tag, the same dataset as its input, the cloning's metrics
    assert pretrain.data.tags["lever_flow.upstream.demonstrate"] == demonstrate.info.run_id
    inputs = {i.dataset.name: i for i in mlflow.get_run(pretrain.info.run_id).inputs.dataset_inputs}
    used = inputs["demonstrations"]  # beside the episodes that scored it (held-out, the paper's five)
    assert used.dataset.digest == shown.dataset.digest
    assert {t.key: t.value for t in used.tags} == {"mlflow.data.context": "training"}
    for name in ("train/bc_loss", "train/bc_filter_rate"):
        assert [m.step for m in client(cwd).get_metric_history(pretrain.info.run_id, name)] == [1]
    assert 0 <= pretrain.data.metrics["train/bc_filter_rate"] <= 1
    # the same workflow again: the demonstrate stage is reused, and so is what only depends on it
    said.clear()
    engine.run_workflow(load_workflow(cwd / "demos.yaml"), tracking_uri=uri, echo=said.append)
    assert said[0] == f"demonstrate: cached (run {demonstrate.info.run_id})"
    assert said[1] == f"pretrain: cached (run {pretrain.info.run_id})"
    from typer.testing import CliRunner

    from lever_flow.cli import app

    listing = CliRunner().invoke(app, ["runs", "--tracking-uri", uri])
    assert listing.exit_code == 0 and "demonstrate  CACHED    demonstrate/success_rate" in listing.stdout


def test_a_resumed_workflow_trains_again_on_the_demonstrations_it_recorded(engine, monkeypatch):
    from lever_flow.workflow.loader import load_workflow

    engine, cwd = engine
    uri = f"sqlite:///{cwd / 'mlflow.db'}"
    real, failing = engine._stage_runner, {"train"}

    def runner(kind):
        def run(params, upstream):
            if kind in failing:
                raise KeyboardInterrupt
            return real(kind)(params, upstream)

        return run

    monkeypatch.setattr(engine, "_stage_runner", runner)
    loaded = load_workflow(cwd / "demos.yaml")
    with pytest.raises(KeyboardInterrupt):
        engine.run_workflow(loaded, tracking_uri=uri, echo=lambda line: None)
    parent = next(r for r in runs_of(cwd) if "lever_flow.workflow" in r.data.tags)
    failing.clear()
    said = []
    engine.run_workflow(loaded, tracking_uri=uri, resume_run_id=parent.info.run_id, echo=said.append)
    assert said[0].startswith("demonstrate: finished earlier") and said[1].startswith("pretrain: running")
    stages = stage_runs(cwd, parent.info.run_id)
    assert stages["pretrain"].info.status == "FINISHED"
    assert (
        stages["pretrain"].data.tags["lever_flow.upstream.demonstrate"] == stages["demonstrate"].info.run_id
    )
    assert "train/bc_loss" in stages["pretrain"].data.metrics


def test_the_demos_workflow_plans_demonstrate_pretrain_finetune_deploy_explain():
    from typer.testing import CliRunner

    from lever_flow.cli import app
    from lever_flow.workflow.loader import load_workflow

    result = CliRunner().invoke(app, ["run", str(ROOT / "workflows" / "demos.yaml"), "--dry-run"])
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines() == [
        "demonstrate: demonstrate",
        "pretrain: train <- demonstrate",
        "finetune: train <- pretrain",
        "deploy: deploy <- finetune",
        "explain: explain <- deploy",
    ]
    demos = load_workflow(ROOT / "workflows" / "demos.yaml")
    demonstrate, pretrain = demos.stage_params("demonstrate"), demos.stage_params("pretrain")
    assert demonstrate.backend == pretrain.backend == "pybullet"
    assert pretrain.agent.epochs * pretrain.agent.episodes_per_epoch <= 300
    finetune = demos.stage_params("finetune")  # as paper.yaml's: MuJoCo, randomised, on the pretrain's replay
    assert finetune.backend == "mujoco" and finetune.task.randomization.enabled
    assert finetune.agent.upstream_replay_share > 0


BAD = "name: x\nstages:\n  d:\n    kind: demonstrate\n"
TRAIN = "  t:\n    kind: train\n    needs: [d]\n"


@pytest.mark.parametrize(
    ("content", "overrides", "message"),
    [
        (
            BAD + "    params:\n      demonstrations: {episodes: 0}\n",
            [],
            ":6: stages.d.params.demonstrations: episodes=0 must be 1 to 100,000",
        ),
        (BAD, ["d.demonstrations.episodes=0"], "bad.yaml -S d.demonstrations.episodes=0: stages.d.params."),
        (
            BAD + TRAIN + "    params:\n      agent: {demonstrations: {batch_share: 1.5}}\n",
            [],
            ":9: stages.t.params.agent.demonstrations: batch_share=1.5 must be in (0, 1)",
        ),
        (
            BAD + TRAIN + "    params:\n      agent:\n        demonstrations: {bc_weight: -1}\n",
            [],
            ":10: stages.t.params.agent.demonstrations: bc_weight=-1.0 must be finite and not negative",
        ),
        (
            BAD + TRAIN + "    params:\n      agent: {demonstrations: {bc_weight: .inf}}\n",
            [],
            "stages.t.params.agent.demonstrations.bc_weight: Input should be a finite number",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  p: {kind: deploy, needs: [a]}\n"
            "  e: {kind: explain, needs: [p]}\n  t:\n    kind: train\n    needs: [e]\n",
            [],
            ":8: stages.t.needs: the train stage cannot use explain stage 'e' (it can use one train stage "
            "and one demonstrate stage)",
        ),
        (
            BAD + "  d2: {kind: demonstrate}\n  t: {kind: train, needs: [d, d2]}\n",
            [],
            ":6: stages.t.needs: the train stage can use one demonstrate stage, not 'd' and 'd2'",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  b: {kind: train}\n  t: {kind: train, needs: [a, b]}\n",
            [],
            ":5: stages.t.needs: the train stage can use one train stage, not 'a' and 'b'",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  d: {kind: demonstrate, needs: [a]}\n",
            [],
            ":4: stages.d.needs: the demonstrate stage cannot use train stage 'a' (it can use no other "
            "stage)",
        ),
        (
            "name: x\nstages:\n  a: {kind: train}\n  d: {kind: demonstrate}\n  t:\n    kind: train\n"
            "    needs: [a, d]\n    params:\n      agent: {upstream_replay_share: 0.8}\n",
            [],
            ":9: stages.t.params.agent.demonstrations.batch_share: demonstrations.batch_share=0.25 and "
            "upstream_replay_share=0.8 leave no share",
        ),
        (
            BAD + TRAIN + "    params:\n      task: {horizon: 10}\n",
            [],
            ":9: stages.t.params.task.horizon: horizon=10, but the demonstrations of stage 'd' have "
            "horizon=100",
        ),
        (
            BAD + "    params:\n      demonstrations: {episodes: 5, batch_share: 0.5}\n",
            [],
            ":6: stages.d.params.demonstrations.batch_share: not read by this stage: the train stage that "
            "needs this one sets it (agent.demonstrations.batch_share)",
        ),
        (
            BAD + TRAIN + "    params:\n      agent: {demonstrations: {episodes: 5}}\n",
            [],
            ":9: stages.t.params.agent.demonstrations.episodes: not read by this stage: the demonstrate",
        ),
        (
            BAD + "    params:\n      task: {randomization: {enabled: true}}\n",
            [],
            ":6: stages.d.params.task.randomization.enabled: backend pybullet cannot randomise dynamics",
        ),
        (
            BAD + "    params:\n      seed: -1\n",
            [],
            ":6: stages.d.params.seed: Input should be greater than or equal to 0",
        ),
    ],
)
def test_bad_demonstration_input_is_one_line_exit_2(tmp_path, content, overrides, message):
    assert yaml.safe_load(content)  # the row is valid YAML: what is refused is its content
    assert_refused(tmp_path, content, overrides, message, ["run", "--dry-run"])
    assert not (tmp_path / "mlflow.db").exists()
