"""Analytic forward kinematics against the published pose and against PyBullet's own link frames."""

import numpy as np
import pytest

from envs import kinematics
from envs.params import HOME
from envs.pybullet_sim import PyBulletSim

LOWER = np.array([-np.pi, -1.5, -1.5, -1.7])
UPPER = np.array([np.pi, 1.5, 1.4, 1.97])


def test_end_effector_at_zero_is_the_published_point():
    np.testing.assert_allclose(kinematics.forward_kinematics(np.zeros(4)), [0.286, 0.0, 0.2045], atol=1e-9)


def test_upper_arm_offset_and_reach_match_robotis():
    assert kinematics.UPPER_ARM_LENGTH == pytest.approx(0.13023, abs=1e-5)
    assert kinematics.UPPER_ARM_OFFSET == pytest.approx(0.1853, abs=1e-4)
    assert kinematics.UPPER_ARM_LENGTH + kinematics.FOREARM + kinematics.WRIST == pytest.approx(
        0.380, abs=1e-3
    )


def test_pybullet_end_effector_matches_analytic_fk_at_50_random_configurations():
    sim = PyBulletSim()
    rng = np.random.default_rng(2024)
    try:
        for _ in range(50):
            q = rng.uniform(LOWER, UPPER)
            sim.reset(np.array([0.2, 0.0, 0.0]), 0.0, 0.0, q, 0.0)
            np.testing.assert_allclose(sim.state().end_effector, kinematics.forward_kinematics(q), atol=1e-6)
    finally:
        sim.close()


def test_planar_ik_inverts_fk():
    rng = np.random.default_rng(7)
    solved = 0
    for _ in range(200):
        q = rng.uniform(LOWER, UPPER)
        x = kinematics.forward_kinematics(q)
        pitch = q[1] + q[2] + q[3]
        solution = kinematics.planar_ik(*kinematics.to_arm_plane(x, q[0]), pitch)
        if solution is None:  # the other elbow branch, or outside limits
            continue
        solved += 1
        np.testing.assert_allclose(kinematics.forward_kinematics(np.array([q[0], *solution])), x, atol=1e-9)
    assert solved > 50


def test_planar_ik_refuses_points_out_of_reach():
    assert kinematics.planar_ik(0.6, 0.1, 0.0) is None


def test_home_pose_is_above_the_table():
    assert kinematics.forward_kinematics(np.array(HOME))[2] > 0.15
