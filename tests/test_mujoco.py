"""The MuJoCo back-end against the one parameter module, the analytic kinematics and PyBullet."""

import mujoco
import numpy as np
import pytest

from envs import kinematics, mjcf, params
from envs.mujoco_sim import LeverMuJoCoEnv, MuJoCoSim
from envs.pybullet_sim import LeverPyBulletEnv, PyBulletSim

LOWER = np.array([-np.pi, -1.5, -1.5, -1.7])
UPPER = np.array([np.pi, 1.5, 1.4, 1.97])


def test_checked_in_scene_is_generated_from_params():
    assert mjcf.SCENE_XML.read_text() == mjcf.to_mjcf(), "lever_scene.xml is stale: run `python -m envs.mjcf`"


def test_servos_and_lever_carry_the_published_and_declared_values():
    m = MuJoCoSim().model
    for name in params.ARM_JOINT_NAMES:
        actuator, joint = m.actuator(name), m.joint(name)
        assert actuator.gainprm[0] == params.ARM_SERVO_KP
        np.testing.assert_allclose(actuator.forcerange, [-4.1, 4.1])
        assert m.dof_armature[joint.dofadr[0]] == params.ARM_ARMATURE
        assert m.dof_frictionloss[joint.dofadr[0]] == params.ARM_FRICTIONLOSS
    lever = m.joint("lever_joint")
    assert m.dof_frictionloss[lever.dofadr[0]] == params.LEVER_FRICTION
    assert m.dof_damping[lever.dofadr[0]] == params.LEVER_DAMPING
    np.testing.assert_allclose(lever.range, [-params.LEVER_LIMIT, params.LEVER_LIMIT])
    assert m.body("link3").mass[0] == pytest.approx(1.3850917e-01)


def test_mujoco_end_effector_matches_analytic_fk_at_50_random_configurations():
    sim = MuJoCoSim()
    rng = np.random.default_rng(99)
    for _ in range(50):
        q = rng.uniform(LOWER, UPPER)
        sim.reset(np.array([0.2, 0.0, 0.0]), 0.0, 0.0, q, 0.0)
        np.testing.assert_allclose(sim.state().end_effector, kinematics.forward_kinematics(q), atol=1e-6)


@pytest.mark.parametrize("start", ["home", "grasp"])
def test_both_back_ends_observe_the_same_state_identically(start):
    pybullet_env, mujoco_env = LeverPyBulletEnv(), LeverMuJoCoEnv()
    try:
        for seed in range(10):
            a, _ = pybullet_env.reset(seed=seed, options={"start": start})
            b, _ = mujoco_env.reset(seed=seed, options={"start": start})
            for key in a:
                np.testing.assert_allclose(a[key], b[key], atol=1e-4)
    finally:
        pybullet_env.close()
        mujoco_env.close()


def test_lever_pose_reaches_both_back_ends_alike():
    position, heading, angle = np.array([0.21, 0.06, 0.0]), 0.28, -0.7
    q = np.array([heading, 0.3, -0.2, 0.9])
    pb, mj = PyBulletSim(), MuJoCoSim()
    try:
        pb.reset(position, heading, angle, q, 0.01)
        mj.reset(position, heading, angle, q, 0.01)
        a, b = pb.state(), mj.state()
        assert a.lever_angle == pytest.approx(b.lever_angle, abs=1e-9)
        np.testing.assert_allclose(a.end_effector, b.end_effector, atol=1e-6)
        # the handle sits where the task says it does, in MuJoCo's own geometry
        handle = mj.data.geom_xpos[mj.model.geom("lever_link_geom1").id]
        from envs.task import handle_position

        np.testing.assert_allclose(handle, handle_position(position, heading, angle), atol=1e-9)
    finally:
        pb.close()
        mj.close()


def test_both_back_ends_move_the_fingers_alike_under_the_same_actions():
    """One gripper servo model in both back-ends: MuJoCo's fingers used to cross their whole stroke in one
    step where PyBullet's move at the servo's speed (one PyBullet policy lost a quarter of its MuJoCo
    success to it: docs/benchmarks.md)."""
    rng = np.random.default_rng(5)
    pybullet_env, mujoco_env = LeverPyBulletEnv(), LeverMuJoCoEnv()
    finger_gaps = []
    try:
        for seed in range(4):
            pybullet_env.reset(seed=seed, options={"start": "home"})
            mujoco_env.reset(seed=seed, options={"start": "home"})
            arm = np.cumsum(rng.normal(0.0, 0.4, (20, 3)), axis=0).clip(-1, 1)
            gripper = np.where(np.arange(20) < 10, -1.0, 1.0)  # close, then open again
            for action in np.column_stack([arm, gripper]):
                a = pybullet_env.step(action)[0]["observation"]
                b = mujoco_env.step(action)[0]["observation"]
                finger_gaps.append(np.abs(a[4:6] - b[4:6]).max())
    finally:
        pybullet_env.close()
        mujoco_env.close()
    assert max(finger_gaps) < 0.008  # m; 0.024 before MuJoCo's fingers were speed-limited


def test_the_fingers_move_no_faster_than_the_gripper_servo():
    env = LeverMuJoCoEnv()
    obs, _ = env.reset(seed=0)  # home: open, nothing between the fingers
    travel = []
    for _ in range(3):
        before = obs["observation"][4]
        obs, *_ = env.step(np.array([0, 0, 0, -1.0]))
        travel.append(before - obs["observation"][4])
    env.close()
    step = params.GRIPPER_SPEED * env.config.control_period
    np.testing.assert_allclose(travel, step, rtol=0.1)  # full speed, and no faster


def test_one_servo_drives_both_fingers():
    """A rigid linkage: the fingers stay together while they move, not only once they stop (MuJoCo's
    default soft coupling let one stray 4 mm from the other)."""
    env = LeverMuJoCoEnv()
    obs, _ = env.reset(seed=0)  # home: nothing between the fingers
    apart = []
    for gripper in [-1.0] * 10 + [1.0] * 10:
        obs, *_ = env.step(np.array([0, 0, 0, gripper]))
        apart.append(abs(obs["observation"][4] - obs["observation"][5]))
        if len(apart) == 10:
            assert obs["observation"][4] == pytest.approx(params.GRIPPER_CLOSED, abs=1e-3)
    env.close()
    assert max(apart) < 5e-4


@pytest.mark.parametrize("env_class", [LeverMuJoCoEnv, LeverPyBulletEnv])
@pytest.mark.parametrize("bearing", [-0.5, 0.5])
def test_the_gripper_closes_on_the_handle_without_pushing_the_arm_aside(env_class, bearing):
    """The handle sits in the arm's plane at every bearing, so the fingers meet it together. Off the plane
    (the heading about the base origin, 6 mm aside at these bearings) MuJoCo's gripper pushed joint 1
    0.024 rad aside to pinch it, and PyBullet's uncoupled fingers closed 11 mm apart, as no real
    gripper can: a policy learned such grips in PyBullet and lost them in MuJoCo."""
    env = env_class()
    position = (0.22 * np.cos(bearing), 0.22 * np.sin(bearing))
    env.reset(
        seed=0, options={"start": "grasp", "lever_position": position, "lever_angle": 0.3, "goal": -0.3}
    )
    for _ in range(5):
        obs, *_ = env.step(np.array([0, 0, 0, -1.0]))
    joints = obs["observation"]
    env.close()
    assert joints[0] == pytest.approx(env.episode.heading, abs=0.005)
    assert joints[4] == pytest.approx(joints[5], abs=0.001)


def test_the_scene_loads_in_mujoco_directly():
    model = mujoco.MjModel.from_xml_path(str(mjcf.SCENE_XML))
    assert model.nu == 5 and model.neq == 1
