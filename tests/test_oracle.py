"""Proof that the task is solvable with this physics: the scripted oracle."""

from envs.oracle import OracleController, rollout


def test_oracle_succeeds_from_home_in_at_least_90_percent_of_100_seeded_episodes(env):  # both back-ends
    controller = OracleController(env.config)
    results = [rollout(env, controller, seed=seed, options={"start": "home"}) for seed in range(100)]
    success_rate = sum(success for _, success in results) / len(results)
    assert success_rate >= 0.9, f"oracle success {success_rate:.2f}"


def test_oracle_succeeds_from_a_grasping_start(env):
    controller = OracleController(env.config)
    results = [rollout(env, controller, seed=1000 + s, options={"start": "grasp"}) for s in range(20)]
    assert sum(success for _, success in results) >= 18
