"""A policy that remembers its last actions (``AgentConfig.previous_actions``): what it reads, how it trains,
saves, loads, fine-tunes from a policy without memory, and acts in an episode as it was trained."""

import dataclasses

import numpy as np
import pytest
import torch
from point_env import PointGoalEnv
from tiny import DEPLOY_STAGE, LEARNS, PRETRAIN_STAGE

from lever_flow.agent import history
from lever_flow.agent.checkpoint import fine_tune_agent, load_agent, load_policy, save_checkpoint, save_policy
from lever_flow.agent.config import AgentConfig
from lever_flow.agent.loop import train
from lever_flow.episodes.record import run_episode

TINY = LEARNS


class PointEpisodeEnv(PointGoalEnv):
    """The tiny env with what ``run_episode`` reads of a lever env: its episode and config."""

    class config:
        success_threshold = PointGoalEnv.threshold

    class episode:
        start = "home"

    def _info(self):
        return {**super()._info(), "lever_angle_error": float(np.linalg.norm(self.point - self.goal))}


def test_the_wrapper_appends_the_last_actions_newest_first_and_the_episode_rebuilds_them():
    env = history.PreviousActions(PointGoalEnv(), 2)
    assert env.observation_space["observation"].shape == (2 + 2 * 2,)
    observation, _ = env.reset(seed=0)
    seen, actions = [observation["observation"]], np.array([[0.5, -0.5], [1.0, 0.25], [-2.0, 0.0]])
    for action in actions:
        observation, *_ = env.step(action)
        seen.append(observation["observation"])
    assert np.array_equal(seen[0][2:], [0, 0, 0, 0])
    assert np.array_equal(seen[3][2:], [-1.0, 0.0, 1.0, 0.25])  # newest first, clipped as the env clips
    states = np.array([s[:2] for s in seen])  # the env's own observation at each step
    inputs = history.policy_inputs(states, np.clip(actions, -1, 1).astype(np.float32), 2)
    assert np.array_equal(inputs, np.array(seen))


def test_a_replay_recorded_without_memory_reads_as_the_wrapper_would_have_observed_it():
    from tensordict import TensorDict

    actions = torch.arange(12, dtype=torch.float32).reshape(1, 6, 2)
    observations = torch.zeros(1, 6, 3)
    episodes = TensorDict(
        {"action": actions, "observation": observations, "next": {"observation": observations + 1}}, [1, 6]
    )
    extended = history.episodes_with_actions(episodes, 2)
    assert extended.get("observation")[0, 3].tolist() == [0, 0, 0, 4, 5, 2, 3]  # a_2, a_1
    assert extended.get(("next", "observation"))[0, 3].tolist() == [1, 1, 1, 6, 7, 4, 5]  # a_3, a_2
    assert extended.get("observation")[0, 0].tolist() == [0] * 7


def test_a_policy_with_memory_learns_the_tiny_goal_env():
    result = train(PointGoalEnv, dataclasses.replace(TINY, previous_actions=2), progress=False)
    assert result.history[-1].success_rate >= 0.9, [m.success_rate for m in result.history]
    assert result.agent.observation_size == 2 + 2 * 2


def test_a_policy_with_memory_saves_loads_and_acts_in_an_episode_as_in_training(tmp_path):
    config = dataclasses.replace(TINY, epochs=2, previous_actions=3)
    agent = train(PointGoalEnv, config, progress=False).agent
    save_policy(agent, tmp_path / "policy.pt")
    policy = load_policy(tmp_path / "policy.pt")
    assert (policy.input_size, policy.history_size) == (2 + 2 + 3 * 2, 3 * 2)
    record = run_episode(PointEpisodeEnv(), policy, seed=5)
    # the actions the episode took are those the trained agent takes on the wrapped env's observations
    env = history.PreviousActions(PointEpisodeEnv(), 3)
    observation, _ = env.reset(seed=5)
    for action in record.actions:
        with torch.no_grad():
            expected = agent.policy(
                torch.as_tensor(observation["observation"])[None],
                torch.as_tensor(observation["desired_goal"])[None],
            )[0].numpy()
        np.testing.assert_allclose(action, expected, atol=1e-6)
        observation, *_ = env.step(action)


def test_a_fine_tune_that_adds_memory_starts_from_the_very_policy_it_was_given(tmp_path):
    pretrained = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1), progress=False).agent
    save_checkpoint(pretrained, tmp_path / "pretrain.pt", include_replay=True)
    config = dataclasses.replace(TINY, epochs=1, previous_actions=2, upstream_replay_share=0.5)
    agent = fine_tune_agent(tmp_path / "pretrain.pt", config, PointGoalEnv())
    states = torch.randn(16, 4)  # observation 2, goal 2
    remembered = torch.rand(16, 4) * 2 - 1
    with torch.no_grad():
        before = pretrained.state_policy()(states)
        after = agent.state_policy()(torch.cat([states, remembered], -1))
    torch.testing.assert_close(after, before)
    result = train(PointGoalEnv, config, agent=agent, progress=False)  # the upstream replay fits the batches
    assert result.agent.upstream_replay.episodes().get("observation").shape[-1] == 2 + 2 * 2


def test_memory_is_kept_on_resume_and_never_taken_away_by_a_fine_tune(tmp_path):
    agent = train(PointGoalEnv, dataclasses.replace(TINY, epochs=1, previous_actions=2), progress=False).agent
    save_checkpoint(agent, tmp_path / "agent.pt", include_replay=True)
    with pytest.raises(ValueError, match="previous_actions=1: the agent was trained with previous_actions=2"):
        train(
            PointGoalEnv,
            dataclasses.replace(agent.config, previous_actions=1),
            agent=load_agent(tmp_path / "agent.pt", PointGoalEnv()),
        )
    with pytest.raises(
        ValueError, match="previous_actions=0: the checkpoint's policy reads its last 2 actions"
    ):
        fine_tune_agent(tmp_path / "agent.pt", dataclasses.replace(TINY, previous_actions=0), PointGoalEnv())


def test_memory_past_its_bound_is_refused():
    with pytest.raises(ValueError, match="previous_actions=11 must be 0 to 10"):
        AgentConfig(previous_actions=11)


REMEMBERING = (
    "name: remembering\nstages:\n"
    + PRETRAIN_STAGE.replace("batch_size: 16}", "batch_size: 16,\n              previous_actions: 2}")
    + DEPLOY_STAGE.replace("episodes: [", "episodes: [{start: grasp, lever_angle: -0.2, goal: 0.4}, ")
    + "  explain:\n    kind: explain\n    needs: [deploy]\n    params: {second_estimator: {max_evals: 100}}\n"
)


def test_a_policy_with_memory_is_logged_wider_deploys_on_the_emulated_arm_and_is_explained_by_feature(
    tmp_path, new_store
):
    from pathlib import Path

    from helpers import lever_flow
    from mlflow.tracking import MlflowClient

    from lever_flow.explain.attributions import Attributions

    (tmp_path / "remembering.yaml").write_text(REMEMBERING)
    new_store(tmp_path)
    result = lever_flow(tmp_path, "run", "remembering.yaml")
    assert result.returncode == 0, result.stderr[-2000:]
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = {r.info.run_name: r for r in c.search_runs(["1"])}
    assert (
        runs["deploy"].info.status == "FINISHED"
        and runs["pretrain"].data.params["pretrain.agent.previous_actions"] == "2"
    )
    model = c.get_logged_model(runs["pretrain"].outputs.model_outputs[0].model_id)
    assert '"shape": [-1, 28]' in (Path(model.artifact_location) / "MLmodel").read_text()  # 20 + 2 x 4
    assert runs["explain"].info.status == "FINISHED"
    explained = {a.path for a in c.list_artifacts(runs["explain"].info.run_id, "explain")}
    assert {"explain/shap_values.npz", "explain/shap_values_grouped.npz"} <= explained
    grouped = c.download_artifacts(
        runs["explain"].info.run_id, "explain/shap_values_grouped.npz", str(tmp_path)
    )
    assert Attributions.load(grouped).additivity_error < 1e-4
