"""The lever goal env on both back-ends: the Gymnasium contract, determinism, physics that can be grasped."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the env)
from envs import kinematics, task
from envs.params import GRIPPER_CLOSED


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")  # unbounded by design
def test_check_env_passes(env):
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("env_id", ["lever_flow/LeverPyBullet-v0", "lever_flow/LeverMuJoCo-v0"])
def test_registered_with_a_fixed_horizon(env_id):
    made = gym.make(env_id)
    try:
        obs, _ = made.reset(seed=0)
        assert made.spec.max_episode_steps == task.TaskConfig.horizon
        assert made.observation_space["observation"].shape == (19,)
        assert made.action_space.shape == (4,)
        assert made.action_space.low.min() == -1.0 and made.action_space.high.max() == 1.0
        steps, truncated, terminated = 0, False, False
        while not (truncated or terminated):
            _, _, terminated, truncated, _ = made.step(made.action_space.sample())
            steps += 1
        assert steps == 100 and truncated and not terminated
    finally:
        made.close()


def test_success_does_not_end_the_episode(env):
    obs, info = env.reset(seed=0, options={"lever_angle": 0.5, "goal": -0.5})
    for _ in range(env.config.horizon - 1):
        obs, reward, terminated, truncated, info = env.step(np.zeros(4))
        assert not terminated and not truncated
    assert env.step(np.zeros(4))[3]


def _trajectory(env, seed, actions):
    obs, _ = env.reset(seed=seed, options={"start": "grasp"})
    out = [obs["observation"]]
    for action in actions:
        out.append(env.step(action)[0]["observation"])
    return np.array(out)


def test_same_seed_gives_the_same_trajectory(env):
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 4))
    first = _trajectory(env, 11, actions)
    _trajectory(env, 12, actions)  # something else in between
    np.testing.assert_array_equal(first, _trajectory(env, 11, actions))
    other = type(env)()
    try:
        np.testing.assert_array_equal(first, _trajectory(other, 11, actions))
    finally:
        other.close()
    assert not np.array_equal(first, _trajectory(env, 13, actions))


def test_observation_matches_the_episode(env):
    obs, info = env.reset(seed=5)
    episode = env.episode
    o = obs["observation"]
    assert o[0] == pytest.approx(kinematics.heading_to(episode.lever_position), abs=1e-6)  # faces the lever
    np.testing.assert_allclose(o[12:15], episode.lever_position, atol=1e-6)
    assert obs["achieved_goal"][0] == o[18] == pytest.approx(episode.lever_angle, abs=1e-6)
    assert obs["desired_goal"][0] == pytest.approx(episode.goal, abs=1e-6)
    assert info["is_success"] is False


def test_joint1_holds_its_heading_whatever_the_agent_does(env):
    obs, _ = env.reset(seed=2)
    heading = obs["observation"][0]
    for _ in range(20):
        obs, *_ = env.step(np.ones(4))
    assert obs["observation"][0] == pytest.approx(heading, abs=1e-3)


@pytest.mark.parametrize("angle", [-1.0, 1.0])
def test_a_released_lever_stays_where_it_is(env, angle):
    other = -0.5 if angle > 0 else 0.5
    obs, _ = env.reset(seed=0, options={"lever_angle": angle, "goal": other})
    for _ in range(40):
        obs, *_ = env.step(np.zeros(4))
    assert obs["achieved_goal"][0] == pytest.approx(angle, abs=1e-3)


def test_grasp_start_holds_the_handle_between_the_fingers(env):
    obs, _ = env.reset(seed=4, options={"start": "grasp", "lever_angle": 0.3, "goal": -0.5})
    episode = env.episode
    handle = task.handle_position(episode.lever_position, episode.heading, episode.lever_angle)
    end_effector = obs["observation"][15:18] + episode.lever_position
    assert np.linalg.norm(end_effector - handle) < 0.005
    for _ in range(5):  # close
        obs, *_ = env.step(np.array([0, 0, 0, -1.0]))
    fingers = obs["observation"][4:6]
    assert np.all(fingers > GRIPPER_CLOSED + 0.003), "fingers stopped on the handle, not closed on air"


def test_the_grasped_lever_turns_with_the_arm_without_slipping(env):
    from envs.oracle import OracleController

    controller = OracleController(env.config)
    obs, _ = env.reset(seed=4, options={"start": "grasp", "lever_angle": -0.6, "goal": 0.8})
    episode, angles, slip = env.episode, [], []
    for _ in range(30):
        obs, *_ = env.step(controller(obs))
        if controller.phase != "turn":
            continue
        angle = obs["achieved_goal"][0]
        handle = task.handle_position(episode.lever_position, episode.heading, angle)
        slip.append(np.linalg.norm(obs["observation"][15:18] + episode.lever_position - handle))
        angles.append(angle)
    assert max(angles) - min(angles) > 1.0, "the lever turned with the gripper"
    assert max(slip) < 0.006, f"the handle stayed between the fingers (slip {max(slip) * 1000:.1f} mm)"


def test_rgb_render():
    from envs.pybullet_sim import LeverPyBulletEnv

    env = LeverPyBulletEnv(render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    env.close()
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8 and image.std() > 0


def test_unknown_render_mode_is_refused():
    from envs.pybullet_sim import LeverPyBulletEnv

    with pytest.raises(ValueError, match="render_mode"):
        LeverPyBulletEnv(render_mode="hologram")


def test_bad_reset_options_raise(env):
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"speed": 2})
    with pytest.raises(ValueError, match="out of reach"):
        env.reset(options={"lever_position": (0.5, 0.2)})
