"""Reality profiles: each held-out arm changes what it names and nothing else, in MuJoCo."""

import dataclasses

import numpy as np
import pytest

from envs.mujoco_sim import _RANDOMISED, LeverMuJoCoEnv
from envs.reality import NOMINAL, PROFILES, RealityProfile, profile

# the model arrays a profile's field may write; the fields that move the arm or the lever (the rest only
# change what the policy reads)
MODEL_ARRAYS = {
    "servo_stiffness": {"actuator_gainprm", "actuator_biasprm"},
    "joint_friction_scale": {"dof_frictionloss"},
    "lever_friction_scale": {"dof_frictionloss"},
    "lever_damping_scale": {"dof_damping"},
}
SENSING = {"lever_count", "lever_gain_error", "lever_noise"}
START = {
    "start": "grasp",
    "lever_angle": 0.5,
    "goal": -0.3,
    "lever_position": (0.22, 0.0),
}  # it moves the lever


def model_arrays(env) -> dict[str, np.ndarray]:
    return {name: getattr(env.sim.model, name).copy() for name in _RANDOMISED}


def rollout(reality: RealityProfile, steps: int = 30):
    """The same open-loop actions from the same start: what the policy read, and where the arm truly was."""
    env = LeverMuJoCoEnv(reality=reality)
    observation, _ = env.reset(seed=3, options=START)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 4))
    read, true = [observation["observation"]], [env.sim.state().joint_positions]
    for action in actions:
        observation, *_ = env.step(action)
        read.append(observation["observation"])
        true.append(env.sim.state().joint_positions)
    arrays = model_arrays(env)
    env.close()
    return np.array(read), np.array(true), arrays


NOMINAL_RUN = None


def nominal_run():
    global NOMINAL_RUN
    if NOMINAL_RUN is None:
        NOMINAL_RUN = rollout(NOMINAL)
    return NOMINAL_RUN


@pytest.mark.parametrize("name", [n for n in PROFILES if n != "nominal"])
def test_each_reality_profile_changes_what_it_names_and_nothing_else(name):
    reality = PROFILES[name]
    changed = set(reality.changed())
    assert changed, f"{name} departs from the model in nothing"
    read, true, arrays = rollout(reality)
    nominal_read, nominal_true, nominal_arrays = nominal_run()
    written = {a for a in arrays if not np.array_equal(arrays[a], nominal_arrays[a])}
    assert written == set().union(*(MODEL_ARRAYS.get(field, set()) for field in changed))
    moves = changed - SENSING
    # the arm moves otherwise exactly when the profile changes its physics or its timing
    assert np.array_equal(true, nominal_true) == (not moves), (name, moves)
    # and the policy reads otherwise (a sensing profile's arm moves as the model's, read late or coarsely)
    assert not np.array_equal(read, nominal_read)
    if not moves:
        differ = np.flatnonzero(np.any(read != nominal_read, axis=0))
        if changed <= {"lever_count", "lever_gain_error", "lever_noise"}:
            assert differ.tolist() == [18], differ  # the lever angle alone


def test_the_lever_sensor_reads_in_counts_of_its_adc():
    reality = PROFILES["lever_sensor"]
    env = LeverMuJoCoEnv(reality=reality)
    observation, _ = env.reset(seed=1, options=START)
    for _ in range(5):
        counts = observation["observation"][18] / reality.lever_count
        assert abs(counts - round(counts)) < 1e-3
        assert observation["achieved_goal"][0] == observation["observation"][18]  # what judges success
        observation, *_ = env.step(np.zeros(4))
    env.close()


def test_a_late_command_holds_the_previous_goal_for_its_latency():
    moved = {}
    for latency in (0.0, 0.03):
        reality = RealityProfile("late", "a test", command_latency=latency) if latency else NOMINAL
        env = LeverMuJoCoEnv(reality=reality)
        env.reset(seed=0, options=START)
        before = env.sim.state().joint_positions[1]
        env.step(np.array([1.0, 0.0, 0.0, 1.0]))  # joint 2 asked to move 0.1 rad
        moved[latency] = env.sim.state().joint_positions[1] - before
        env.close()
    assert 0 < moved[0.03] < 0.8 * moved[0.0]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"servo_stiffness": (0.5, 0.5)}, "servo_stiffness=(0.5, 0.5): three in (0, 3]"),
        ({"backlash": 0.2}, "backlash=0.2 is not in [0, 0.05]"),
        ({"command_latency": 0.01, "latency_jitter": 0.02}, "latency_jitter past command_latency"),
    ],
)
def test_a_profile_past_its_bounds_is_refused_naming_the_field(change, message):
    with pytest.raises(ValueError, match=None) as refused:
        dataclasses.replace(PROFILES["worn"], **change)
    assert message in str(refused.value) and "reality worn" in str(refused.value)


def test_an_unknown_profile_names_the_profiles_there_are():
    with pytest.raises(ValueError, match="no reality profile 'slippery' \\(profiles: nominal, soft_servos"):
        profile("slippery")


def test_a_command_latency_of_a_whole_period_is_refused_in_favour_of_whole_steps():
    with pytest.raises(ValueError, match="give whole periods as action_delay_steps"):
        LeverMuJoCoEnv(reality=RealityProfile("slow", "a test", command_latency=0.04, latency_jitter=0.01))
