"""The sim-agnostic task logic: sampling, reward, observation layout, action mapping, bad input."""

import math

import numpy as np
import pytest

from envs import task
from envs.kinematics import forward_kinematics
from envs.params import ARM, GRIPPER_CLOSED, GRIPPER_OPEN

CONFIG = task.TaskConfig()


def test_compute_reward_is_sparse_and_vectorised():
    achieved = np.array([[0.0], [0.02], [0.03], [-0.5]])
    desired = np.array([[0.0], [0.0], [0.0], [-0.476]])
    np.testing.assert_array_equal(task.compute_reward(achieved, desired), [0.0, 0.0, -1.0, 0.0])
    assert task.compute_reward(np.zeros((5, 7, 1)), np.ones((5, 7, 1))).shape == (5, 7)
    assert task.compute_reward(np.array([0.0]), np.array([0.025])) == -1.0  # threshold is strict


def test_sampled_episodes_respect_the_paper_and_our_ranges():
    rng = np.random.default_rng(0)
    episodes = [task.sample_episode(rng, CONFIG) for _ in range(2000)]
    starts = np.array([e.lever_angle for e in episodes])
    goals = np.array([e.goal for e in episodes])
    positions = np.array([e.lever_position for e in episodes])
    assert np.all(np.abs(starts) <= 1.0) and np.all(np.abs(goals) <= 1.0)
    assert np.all(np.abs(starts - goals) > 0.4)
    assert starts.min() < -0.95 and starts.max() > 0.95  # the whole range is used
    distance = np.hypot(positions[:, 0], positions[:, 1])
    bearing = np.arctan2(positions[:, 1], positions[:, 0])
    assert distance.min() >= 0.18 and distance.max() <= 0.26
    assert bearing.min() >= -0.5 and bearing.max() <= 0.5
    assert np.all(positions[:, 2] == 0.0)
    grasping = np.mean([e.start == "grasp" for e in episodes])
    assert {e.start for e in episodes} == {"home", "grasp"} and abs(grasping - 0.5) < 0.05  # the paper's half


def test_every_sampled_lever_position_can_be_grasped_over_the_goal_range():
    rng = np.random.default_rng(1)
    for _ in range(100):
        episode = task.sample_episode(rng, CONFIG)
        for angle in np.linspace(-1.0, 1.0, 9):
            assert task.grasp_joints(episode.lever_position, episode.heading, angle) is not None


def test_the_arm_turns_its_plane_through_the_lever():
    """docs/spec.md: the arm moves in the lever's plane. That plane holds joint 1's axis, 12 mm in front of
    the base frame's origin: atan2 about the origin left a lever at bearing 0.5 rad 6 mm aside."""
    joint1_x = ARM.joint("joint1").xyz[0]
    for position in [(0.2, 0.05), (0.16, 0.12), (0.25, -0.11)]:
        episode = task.sample_episode(np.random.default_rng(3), CONFIG, {"lever_position": position})
        heading = episode.heading
        assert heading == pytest.approx(math.atan2(position[1], position[0] - joint1_x))
        for point in (episode.lever_position, task.handle_position(episode.lever_position, heading, 0.7)):
            aside = -(point[0] - joint1_x) * math.sin(heading) + point[1] * math.cos(heading)
            assert abs(aside) < 1e-12


def test_options_fix_the_initial_conditions():
    options = {"start": "grasp", "lever_angle": 0.5, "goal": -0.3, "lever_position": [0.21, -0.04]}
    episode = task.sample_episode(np.random.default_rng(0), CONFIG, options)
    assert (episode.start, episode.lever_angle, episode.goal) == ("grasp", 0.5, -0.3)
    np.testing.assert_array_equal(episode.lever_position, [0.21, -0.04, 0.0])


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"strat": "home"}, "unknown reset option 'strat'"),
        ({"start": "midair"}, "start='midair' is not one of home, grasp"),
        ({"lever_position": (0.45, 0.0)}, "out of reach"),
        ({"lever_position": (0.02, 0.0)}, "out of reach"),
        ({"lever_position": (0.2, 0.0, 0.1)}, "z must be 0"),
        ({"lever_position": "here"}, "lever_position must be"),
        ({"goal": 1.2}, "goal=1.2 is outside"),
        ({"lever_angle": 0.1, "goal": 0.2}, "not more than 0.4 rad apart"),
    ],
)
def test_bad_options_raise_a_clear_value_error(options, message):
    with pytest.raises(ValueError, match=message):
        task.sample_episode(np.random.default_rng(0), CONFIG, options)


def test_observation_layout_follows_the_spec():
    q = np.arange(6) * 0.1
    qd = np.arange(6) * -0.2
    lever = np.array([0.2, 0.03, 0.0])
    ee = np.array([0.25, 0.04, 0.12])
    obs = task.observation(q, qd, lever, ee, 0.33)
    assert obs.shape == (19,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0:6], q, atol=1e-7)
    np.testing.assert_allclose(obs[6:12], qd, atol=1e-7)
    np.testing.assert_allclose(obs[12:15], lever, atol=1e-7)
    np.testing.assert_allclose(obs[15:18], ee - lever, atol=1e-7)
    assert obs[18] == pytest.approx(0.33)
    assert len(task.STATE_NAMES) == task.STATE_SIZE == 20


def test_actions_are_scaled_relative_changes_and_the_gripper_follows_the_sign_of_a4():
    q = np.array([0.1, 0.2, -0.3, 0.4, 0.0, 0.0])
    targets, gripper = task.joint_targets(q, np.array([1.0, -0.5, 0.0, 0.0]), CONFIG)
    np.testing.assert_allclose(targets, [0.3, -0.35, 0.4])
    assert gripper == GRIPPER_OPEN  # a4 = 0 opens
    _, gripper = task.joint_targets(q, np.array([0, 0, 0, -1e-6]), CONFIG)
    assert gripper == GRIPPER_CLOSED
    targets, _ = task.joint_targets(np.array([0, 1.45, -1.45, 1.95, 0, 0]), np.array([3.0, -1, 1, 1]), CONFIG)
    np.testing.assert_allclose(targets, [1.5, -1.5, 1.97])  # clipped to a_s and to joint limits


def test_a_reach_start_stands_the_open_gripper_behind_the_handle():
    config = task.TaskConfig(grasp_start_probability=0.5, reach_start_probability=0.25)
    rng = np.random.default_rng(3)
    episodes = [task.sample_episode(rng, config) for _ in range(400)]
    shares = {kind: np.mean([e.start == kind for e in episodes]) for kind in task.START_KINDS}
    assert abs(shares["grasp"] - 0.5) < 0.07 and abs(shares["reach"] - 0.25) < 0.07
    for episode in [e for e in episodes if e.start == "reach"][:20]:
        assert task.REACH_STANDOFF[0] <= episode.standoff <= task.REACH_STANDOFF[1]
        joints, gripper = task.initial_joints(episode)
        handle = task.handle_position(episode.lever_position, episode.heading, episode.lever_angle)
        distance = np.linalg.norm(forward_kinematics(joints) - handle)
        assert gripper == GRIPPER_OPEN and 0.0 < distance <= episode.standoff + 1e-6


def test_start_shares_beyond_one_are_refused():
    with pytest.raises(ValueError, match="add up to more than 1"):
        task.TaskConfig(grasp_start_probability=0.8, reach_start_probability=0.3)
    with pytest.raises(ValueError, match=r"reach_start_probability=-0.1 must be in \[0, 1\]"):
        task.TaskConfig(reach_start_probability=-0.1)
