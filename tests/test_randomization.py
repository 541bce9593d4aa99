"""Dynamics randomisation: seeded per-episode draws that reach MuJoCo's physics (off by default)."""

import dataclasses

import numpy as np
import pytest

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.params import HOME, START_POSE_TOLERANCE
from envs.pybullet_sim import LeverPyBulletEnv
from envs.randomization import Dynamics, DynamicsRandomization
from envs.task import TaskConfig

ON = DynamicsRandomization(enabled=True)


def make(**ranges) -> LeverMuJoCoEnv:
    return LeverMuJoCoEnv(TaskConfig(randomization=dataclasses.replace(ON, **ranges)))


def lever_model_values(env):
    sim, m = env.sim, env.sim.model
    return {
        "friction": m.dof_frictionloss[sim._lever_dof],
        "damping": m.dof_damping[sim._lever_dof],
        "mass": m.body_mass[sim._lever_link],
        "kp": m.actuator_gainprm[sim._arm_actuators, 0].copy(),
    }


def test_off_by_default_and_the_model_stays_nominal():
    env = LeverMuJoCoEnv()
    env.reset(seed=0)
    assert env.dynamics == Dynamics()
    values = lever_model_values(env)
    assert values["friction"] == pytest.approx(0.05) and values["kp"] == pytest.approx([50.0] * 4)


def test_draws_are_seeded_per_episode_and_within_range():
    env, other = make(), make()
    draws = []
    for seed in range(20):
        env.reset(seed=seed)
        other.reset(seed=seed)
        assert env.dynamics == other.dynamics
        draws.append(env.dynamics)
    assert len(set(draws)) == 20
    for d in draws:
        assert ON.lever_friction[0] <= d.lever_friction <= ON.lever_friction[1]
        assert ON.handle_length[0] <= d.handle_length <= ON.handle_length[1]
        assert d.action_delay == 0  # delay is off unless asked for...
    delayed, delays = make(action_delay_probability=0.5), set()  # ...and drawn per episode when asked
    for seed in range(20):
        delayed.reset(seed=seed)
        delays.add(delayed.dynamics.action_delay)
    assert delays == {0, 1}


def test_sampled_values_reach_the_model():
    env = make()
    for seed in range(5):
        env.reset(seed=seed)
        d, values = env.dynamics, lever_model_values(env)
        assert values["friction"] == d.lever_friction and values["damping"] == d.lever_damping
        assert values["mass"] == pytest.approx(0.03 * d.lever_mass_scale)
        assert values["kp"] == pytest.approx([50.0 * d.actuator_gain_scale] * 4)
        handle = env.sim.data.geom_xpos[env.sim._handle]
        pivot_to_handle = np.linalg.norm(handle - env.sim.data.xpos[env.sim._lever_link])
        assert pivot_to_handle == pytest.approx(d.handle_length, abs=1e-9)


def test_a_lever_with_little_friction_falls_where_the_nominal_one_stays():
    options = {"lever_angle": 1.0, "goal": 0.0}
    slippery = make(lever_friction=(0.002, 0.002), observation_noise=(0, 0), action_delay_probability=0)
    nominal = LeverMuJoCoEnv()
    for env in (slippery, nominal):
        env.reset(seed=0, options=options)
        for _ in range(20):
            obs, *_ = env.step(np.zeros(4))
        env.final = obs["achieved_goal"][0]
    assert slippery.final > 1.1
    assert nominal.final == pytest.approx(1.0, abs=1e-3)


def test_softer_servos_lag_more():
    moved = {}
    for gain in (0.5, 1.5):
        env = make(actuator_gain_scale=(gain, gain), action_delay_probability=0, observation_noise=(0, 0))
        obs, _ = env.reset(seed=0)
        start = obs["observation"][1]
        obs, *_ = env.step(np.array([1.0, 0, 0, 1.0]))
        moved[gain] = obs["observation"][1] - start
    assert 0 < moved[0.5] < moved[1.5] < 0.1


def test_a_delayed_episode_applies_each_action_one_step_late():
    env = make(action_delay_probability=1.0, observation_noise=(0, 0))
    obs, _ = env.reset(seed=0)
    assert env.dynamics.action_delay == 1
    start = obs["observation"][1]
    obs, *_ = env.step(np.array([1.0, 0, 0, 1.0]))
    assert abs(obs["observation"][1] - start) < 0.005  # the first step applied "hold"
    obs, *_ = env.step(np.zeros(4))
    assert obs["observation"][1] - start > 0.02  # ...the second the first action


def test_observation_noise_is_on_what_the_policy_sees_not_on_the_reward():
    env = make(observation_noise=(0.01, 0.01), action_delay_probability=0)
    obs, _ = env.reset(seed=0)
    state = env.sim.state()
    difference = obs["observation"][:6] - state.joint_positions
    assert 0.002 < np.std(difference) < 0.03
    assert obs["achieved_goal"][0] == pytest.approx(state.lever_angle, abs=1e-6)


def test_a_randomised_home_start_is_off_the_home_pose_within_the_resets_tolerance():
    env = make(observation_noise=(0, 0))
    offsets = []
    for seed in range(30):
        obs, _ = env.reset(seed=seed, options={"start": "home"})
        joints = obs["observation"][:4]
        assert joints[0] == pytest.approx(env.episode.heading, abs=1e-6)  # joint 1 still faces the lever
        offsets.append(joints[1:] - np.array(HOME[1:]))
    offsets = np.array(offsets)
    assert np.all(np.abs(offsets) <= START_POSE_TOLERANCE + 1e-3)  # MuJoCo's reset settles ~1e-3 rad
    assert np.abs(offsets).max() > START_POSE_TOLERANCE / 2 and len({tuple(o) for o in offsets}) == 30
    exact = make(home_pose_error=0.0)
    obs, _ = exact.reset(seed=0, options={"start": "home"})
    assert obs["observation"][1:4] == pytest.approx(HOME[1:], abs=1e-3)


def test_a_grasp_start_keeps_its_grasp_under_randomisation():
    env, nominal = make(observation_noise=(0, 0)), LeverMuJoCoEnv()
    for e in (env, nominal):
        e.reset(seed=3, options={"start": "grasp"})
    assert env.sim.state().joint_positions[:4] == pytest.approx(nominal.sim.state().joint_positions[:4])


def test_pybullet_refuses_randomisation_clearly():
    with pytest.raises(ValueError, match="MuJoCo"):
        LeverPyBulletEnv(TaskConfig(randomization=ON))


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="lever_friction"):
        DynamicsRandomization(lever_friction=(0.1, 0.01))
    with pytest.raises(ValueError, match="action_delay_probability"):
        DynamicsRandomization(action_delay_probability=1.5)
    with pytest.raises(ValueError, match="home_pose_error"):
        DynamicsRandomization(home_pose_error=-0.01)


BENCH = {"joint_gain_spread": 0.2, "command_latency": (0.0, 0.03), "latency_jitter": 0.008,
         "lever_count_probability": 0.5}  # fmt: skip


def test_the_benchs_ranges_draw_joint_gains_latency_and_lever_counts_and_leave_earlier_draws_as_they_were():
    from envs.randomization import LEVER_COUNT_RAD, sample_dynamics

    wide = dataclasses.replace(ON, **BENCH)
    counted = 0
    for seed in range(40):
        plain = sample_dynamics(np.random.default_rng(seed), ON)
        drawn = sample_dynamics(np.random.default_rng(seed), wide)
        assert dataclasses.replace(drawn, joint_gains=(1.0,) * 3, command_latency=0.0, latency_jitter=0.0,
                                   lever_count=0.0) == plain  # fmt: skip
        assert all(0.8 <= g <= 1.2 for g in drawn.joint_gains) and len(set(drawn.joint_gains)) == 3
        assert 0 <= drawn.command_latency <= 0.03 and drawn.latency_jitter == 0.008
        assert drawn.lever_count in (0.0, LEVER_COUNT_RAD)
        counted += drawn.lever_count > 0
    assert 10 <= counted <= 30


def test_an_episodes_joint_gains_reach_the_servos_and_its_counts_read_the_lever():
    env = make(**BENCH, observation_noise=(0.0, 0.0))
    for seed in range(50):  # an episode with a late arm and a lever read in counts
        observation, _ = env.reset(seed=seed, options={"start": "grasp"})
        if env.dynamics.command_latency > 0.02 and env.dynamics.lever_count:
            break
    counts = observation["observation"][18] / env.dynamics.lever_count
    assert abs(counts - round(counts)) < 1e-3
    kp = env.sim.model.actuator_gainprm[env.sim._arm_actuators[1:], 0]
    assert len(set(np.round(kp, 6))) == 3  # each joint its own stiffness
    env.close()
    with pytest.raises(ValueError, match="high \\+ jitter <= 0.045 s"):
        DynamicsRandomization(command_latency=(0.0, 0.04), latency_jitter=0.01)
