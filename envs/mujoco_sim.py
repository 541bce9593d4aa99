"""MuJoCo back-end of the lever task: the slower, more faithful simulator the policy is fine-tuned in."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from envs.lever_env import LeverEnv
from envs.mjcf import SCENE_XML
from envs.params import ARM_JOINT_NAMES, END_EFFECTOR_LINK, GRIPPER_JOINT_NAMES, LEVER
from envs.sim import SimState
from envs.task import TaskConfig

_JOINTS = (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)


class MuJoCoSim:
    """OpenMANIPULATOR-X and lever in MuJoCo: XM430-like position servos, coupled fingers, lever friction."""

    def __init__(self, control_period: float = TaskConfig.control_period, gui: bool = False):
        self.model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
        self.data = mujoco.MjData(self.model)
        self.substeps = max(1, round(control_period / self.model.opt.timestep))
        m = self.model
        joints = [m.joint(name) for name in _JOINTS]
        self._qpos = np.array([j.qposadr[0] for j in joints])
        self._qvel = np.array([j.dofadr[0] for j in joints])
        lever_joint = m.joint(LEVER.joints[0].name)
        self._lever_qpos = int(lever_joint.qposadr[0])
        self._lever_base = m.body(LEVER.links[0].name).id
        self._end_effector = m.site(END_EFFECTOR_LINK).id
        self._renderer = None
        self._viewer = mujoco.viewer.launch_passive(m, self.data) if gui else None

    def reset(self, lever_position, heading, lever_angle, arm_joints, gripper) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.body_pos[self._lever_base] = lever_position
        m.body_quat[self._lever_base] = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))
        positions = np.array([*arm_joints, gripper, gripper], dtype=float)
        d.qpos[self._qpos] = positions
        d.qpos[self._lever_qpos] = lever_angle
        d.ctrl[:] = positions[:5]
        mujoco.mj_forward(m, d)

    def step(self, arm_targets, gripper_target) -> None:
        self.data.ctrl[:4] = arm_targets
        self.data.ctrl[4] = gripper_target
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        if self._viewer is not None:
            self._viewer.sync()

    def state(self) -> SimState:
        d = self.data
        return SimState(
            joint_positions=d.qpos[self._qpos].copy(),
            joint_velocities=d.qvel[self._qvel].copy(),
            end_effector=d.site_xpos[self._end_effector].copy(),
            lever_angle=float(d.qpos[self._lever_qpos]),
        )

    def render(self, width: int, height: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class LeverMuJoCoEnv(LeverEnv):
    """``lever_flow/LeverMuJoCo-v0``: the lever task in MuJoCo."""

    def __init__(self, config: TaskConfig | None = None, render_mode: str | None = None):
        config = config or TaskConfig()
        super().__init__(MuJoCoSim(config.control_period, gui=render_mode == "human"), config, render_mode)
