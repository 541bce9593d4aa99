"""Episode records: what the policy saw and did, saved, logged to MLflow and read back unchanged."""

import mlflow
import numpy as np
import pytest
import torch

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.task import PAPER_TEST_EPISODES, STATE_SIZE, TaskConfig
from lever_flow.episodes.record import EpisodeRecord, run_episode, summary, wilson_interval
from lever_flow.episodes.review import EPISODES_INDEX, load_episodes, log_episodes
from lever_flow.workflow.artefacts import TEST_EPISODES_DIR


class ConstantPolicy(torch.nn.Module):
    def __init__(self, action):
        super().__init__()
        self.action = torch.tensor(action, dtype=torch.float32)

    def forward(self, state):
        assert state.shape[-1] == STATE_SIZE
        return self.action.expand(state.shape[0], -1)


@pytest.fixture(scope="module")
def records():
    env = LeverMuJoCoEnv()
    yield [run_episode(env, ConstantPolicy([0.3, 0.0, 0.0, 1.0]), options=o) for o in PAPER_TEST_EPISODES[:2]]
    env.close()


def test_a_record_holds_every_step_and_the_paper_initial_conditions(records):
    record = records[0]
    horizon = 100
    assert record.states.shape == (horizon + 1, STATE_SIZE) and record.actions.shape == (horizon, 4)
    assert np.allclose(record.actions, [0.3, 0.0, 0.0, 1.0])
    assert record.initial_conditions["start_goal_gap"] == pytest.approx(1.21719255, abs=1e-6)
    assert record.states[0, 18] == pytest.approx(PAPER_TEST_EPISODES[0]["lever_angle"], abs=1e-3)
    assert np.all(np.diff(record.times) > 0)
    # rewards follow the errors they were given for: 0 inside the threshold after the step, else -1
    assert np.array_equal(record.rewards == 0, record.errors[1:] < record.threshold)


def test_records_survive_saving_and_mlflow(records, tmp_path, new_store):
    new_store(tmp_path)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = mlflow.create_experiment("t", artifact_location=str(tmp_path / "mlruns"))
    with mlflow.start_run(experiment_id=experiment) as run:
        metrics = log_episodes(records, "test_episodes")
    assert metrics == summary(records) and metrics["success_rate"] == 0.0
    loaded = load_episodes(run.info.run_id, "test_episodes")
    assert len(loaded) == 2
    for i, (a, b) in enumerate(zip(records, loaded)):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
        assert b.options["goal"] == PAPER_TEST_EPISODES[i]["goal"]
    artefacts = {a.path for a in mlflow.MlflowClient().list_artifacts(run.info.run_id, TEST_EPISODES_DIR)}
    assert {f"{TEST_EPISODES_DIR}/steps.csv", f"{TEST_EPISODES_DIR}/{EPISODES_INDEX}"} <= artefacts


def test_the_summary_scores_each_start_kind_apart():
    env = LeverMuJoCoEnv(TaskConfig(grasp_start_probability=0.5))
    records = [run_episode(env, ConstantPolicy([0.0, 0.0, 0.0, -1.0]), seed=seed) for seed in range(6)]
    env.close()
    starts = [r.options["start"] for r in records]
    assert set(starts) == {"home", "grasp"}  # the seeds chose both kinds
    for r in records:  # final errors: the first episode ends on its goal, the others 1 rad off
        r.lever_errors[-1] = 0.0 if r is records[0] else 1.0
    got = summary(records)
    assert got["success_rate"] == pytest.approx(1 / 6)
    assert got[f"success_rate_{starts[0]}"] == pytest.approx(1 / starts.count(starts[0]))
    other = "grasp" if starts[0] == "home" else "home"
    assert got[f"success_rate_{other}"] == 0.0


def test_a_record_round_trips_through_npz(records, tmp_path):
    records[1].save(tmp_path / "e.npz")
    loaded = EpisodeRecord.load(tmp_path / "e.npz")
    assert loaded.final_error == records[1].final_error and loaded.success == records[1].success


def _record_with_errors(errors) -> EpisodeRecord:
    """A record whose lever ends each step ``errors[t]`` rad from a goal of 0.3 rad."""
    steps = len(errors)
    states = np.zeros((steps, STATE_SIZE), dtype=np.float32)
    states[:, 18], states[:, 19] = 0.3 + np.asarray(errors), 0.3
    zeros = np.zeros((steps - 1, 4), dtype=np.float32)
    times = np.arange(steps) * 0.05
    return EpisodeRecord(states, zeros, zeros[:, 0], np.zeros((steps, 3)), times, np.abs(np.asarray(errors)))


def test_the_summary_tells_near_misses_and_goals_reached_then_lost_from_the_rest():
    records = [
        _record_with_errors([0.8, 0.3, 0.01]),  # success
        _record_with_errors([0.8, 0.01, 0.04]),  # reached, then ended a near miss (< 2 x 0.025)
        _record_with_errors([0.8, -0.02, -0.3]),  # reached, then lost
        _record_with_errors([0.8, 0.5, -0.049]),  # never reached, a near miss
        _record_with_errors([0.8, 0.5, 0.051]),  # neither
    ]
    assert [(r.success, r.reached, r.near_miss) for r in records] == [
        (True, True, False),
        (False, True, True),
        (False, True, False),
        (False, False, True),
        (False, False, False),
    ]
    got = summary(records)
    assert got["success_rate"] == pytest.approx(0.2)
    assert got["reached_rate"] == pytest.approx(0.6)
    assert got["near_miss_rate"] == pytest.approx(0.4)
    assert (got["success_rate_ci95_low"], got["success_rate_ci95_high"]) == wilson_interval(1, 5)


@pytest.mark.parametrize(
    "successes, trials, low, high",
    [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (82, 100, 0.7333, 0.8830), (50, 100, 0.4038, 0.5962)],
)
def test_the_success_interval_is_wilsons(successes, trials, low, high):
    """Published 95 % Wilson intervals; at 0 and 1 the interval is not empty, as a normal one would be."""
    assert wilson_interval(successes, trials) == pytest.approx((low, high), abs=1e-4)


def test_an_episode_succeeds_by_the_envs_rule_even_where_the_lever_angle_it_observed_is_noisy():
    from envs.randomization import DynamicsRandomization

    noisy = DynamicsRandomization(enabled=True, observation_noise=(0.05, 0.05))  # 2 thresholds of noise
    env = LeverMuJoCoEnv(TaskConfig(min_start_goal_gap=0.0, randomization=noisy))
    options = {"start": "home", "lever_angle": 0.3, "goal": 0.31, "lever_position": (0.22, 0.0)}
    record = run_episode(env, ConstantPolicy([0.0, 0.0, 0.0, 1.0]), seed=3, options=options)
    env.close()
    observed = np.abs(record.states[:, 18] - record.states[:, 19])
    assert np.any(observed >= record.threshold)  # the states alone would call some steps failures
    assert np.all(record.errors < record.threshold) and record.success  # the arm never touched the lever
    assert record.rewards.max() == record.rewards.min() == 0.0  # the env rewarded every step
