"""PyBullet back-end of the lever task: the fast simulator the policy is pretrained in."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import weakref

import numpy as np

from envs import check_randomization
from envs.lever_env import LeverEnv
from envs.params import (
    ARM,
    ARM_JOINT_NAMES,
    END_EFFECTOR_LINK,
    GRIPPER_ARMATURE,
    GRIPPER_JOINT_NAMES,
    LEVER,
)
from envs.sim import SimState
from envs.task import TaskConfig
from envs.urdf import ARM_URDF, LEVER_URDF


@contextlib.contextmanager
def _quiet():
    """pybullet prints its build time from C on import and on connect; keep the CLI's output clean."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:  # restored however the block ends, a stop signal between the two redirections included
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # C's stdio buffers, written while the fds are still /dev/null
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)


with _quiet():
    import pybullet
    from pybullet_utils.bullet_client import BulletClient


def _disconnect(client: BulletClient) -> None:
    with contextlib.suppress(Exception):
        client.disconnect()


TIMESTEP = 1.0 / 240.0  # s, PyBullet's default physics step
_JOINTS = (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)
_FORCES = [ARM.joint(name).effort for name in _JOINTS]
_SPEEDS = [ARM.joint(name).velocity for name in _JOINTS]


class PyBulletSim:
    """OpenMANIPULATOR-X and lever in PyBullet: position-controlled joints, a lever with axis friction."""

    def __init__(self, control_period: float = TaskConfig.control_period, gui: bool = False):
        self.substeps = max(1, round(control_period / TIMESTEP))
        with _quiet():
            self.client = BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        # disconnect when closed, collected or at exit, before pybullet itself is torn down
        self._disconnect = weakref.finalize(self, _disconnect, self.client)
        c = self.client
        self.client_id = c._client  # BulletClient's connection id, for the direct calls below
        c.setTimeStep(TIMESTEP)
        # order contact pairs independently of history: the same reset then gives the same trajectory
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        c.setGravity(0, 0, -9.81)
        c.createMultiBody(0, c.createCollisionShape(pybullet.GEOM_PLANE))
        self.arm = c.loadURDF(str(ARM_URDF), useFixedBase=True)
        self.lever = c.loadURDF(str(LEVER_URDF), useFixedBase=True)
        names = {c.getJointInfo(self.arm, i)[1].decode(): i for i in range(c.getNumJoints(self.arm))}
        links = {c.getJointInfo(self.arm, i)[12].decode(): i for i in range(c.getNumJoints(self.arm))}
        self.joint_ids = [names[name] for name in _JOINTS]
        self.end_effector_id = links[END_EFFECTOR_LINK]
        self.lever_joint_id = 0
        self._lever_com = c.getDynamicsInfo(self.lever, -1)[3]
        lever_joint = LEVER.joint("lever_joint")
        # Coulomb friction at the lever axis as PyBullet models it: a velocity motor holding zero speed
        # with the friction torque as its force limit; viscous damping as joint damping.
        c.setJointMotorControl2(
            self.lever,
            self.lever_joint_id,
            pybullet.VELOCITY_CONTROL,
            targetVelocity=0.0,
            force=lever_joint.friction,
        )
        c.changeDynamics(self.lever, self.lever_joint_id, jointDamping=lever_joint.damping)
        for joint_id in self.joint_ids:
            c.changeDynamics(self.arm, joint_id, jointDamping=0.0)
        for joint_id in self.joint_ids[4:]:
            finger_mass = c.getDynamicsInfo(self.arm, joint_id)[0]
            c.changeDynamics(self.arm, joint_id, mass=finger_mass + GRIPPER_ARMATURE)
        self._initial = c.saveState()

    def reset(self, lever_position, heading, lever_angle, arm_joints, gripper, dynamics=None) -> None:
        check_randomization("pybullet", dynamics is not None and dynamics.changes_physics)
        c = self.client
        c.restoreState(self._initial)
        # PyBullet places a base by its centre of mass, not its URDF frame: shift by the COM offset
        orientation = c.getQuaternionFromEuler((0.0, 0.0, heading))
        com, _ = c.multiplyTransforms(
            [float(v) for v in lever_position], orientation, self._lever_com, (0, 0, 0, 1)
        )
        c.resetBasePositionAndOrientation(self.lever, com, orientation)
        c.resetJointState(self.lever, self.lever_joint_id, float(lever_angle), 0.0)
        positions = [*map(float, arm_joints), float(gripper), float(gripper)]
        for joint_id, position in zip(self.joint_ids, positions):
            c.resetJointState(self.arm, joint_id, position, 0.0)
        self.command(positions)

    # The hot path calls pybullet's functions directly: BulletClient's attribute lookup costs more per
    # call than a physics substep's share of the env's budget.

    def step(self, arm_targets, gripper_target) -> None:
        self.command([*map(float, arm_targets), float(gripper_target), float(gripper_target)])
        for _ in range(self.substeps):
            pybullet.stepSimulation(physicsClientId=self.client_id)

    def command(self, targets: list[float]) -> None:
        """Set the servo targets (joint1..4, both fingers) without stepping."""
        for joint_id, target, force, speed in zip(self.joint_ids, targets, _FORCES, _SPEEDS):
            pybullet.setJointMotorControl2(
                self.arm,
                joint_id,
                pybullet.POSITION_CONTROL,
                targetPosition=target,
                force=force,
                maxVelocity=speed,
                physicsClientId=self.client_id,
            )

    def state(self) -> SimState:
        cid = self.client_id
        joints = pybullet.getJointStates(self.arm, self.joint_ids, physicsClientId=cid)
        end_effector = pybullet.getLinkState(
            self.arm, self.end_effector_id, computeForwardKinematics=True, physicsClientId=cid
        )[4]
        return SimState(
            joint_positions=np.array([j[0] for j in joints]),
            joint_velocities=np.array([j[1] for j in joints]),
            end_effector=np.array(end_effector),
            lever_angle=pybullet.getJointState(self.lever, self.lever_joint_id, physicsClientId=cid)[0],
        )

    def render(self, width: int, height: int) -> np.ndarray:
        c = self.client
        view = c.computeViewMatrixFromYawPitchRoll((0.15, 0.0, 0.08), 0.55, 50.0, -25.0, 0.0, 2)
        projection = c.computeProjectionMatrixFOV(60.0, width / height, 0.01, 5.0)
        image = c.getCameraImage(width, height, view, projection, renderer=pybullet.ER_TINY_RENDERER)[2]
        return np.asarray(image, dtype=np.uint8).reshape(height, width, 4)[..., :3]

    def close(self) -> None:
        self._disconnect()  # idempotent
        self.client = None


class LeverPyBulletEnv(LeverEnv):
    """``lever_flow/LeverPyBullet-v0``: the lever task in PyBullet (DIRECT, or a window for "human")."""

    def __init__(self, config: TaskConfig | None = None, render_mode: str | None = None):
        config = config or TaskConfig()
        if config.randomization.enabled:
            raise ValueError("randomization.enabled: dynamics randomisation needs the MuJoCo back-end")
        super().__init__(PyBulletSim(config.control_period, gui=render_mode == "human"), config, render_mode)
