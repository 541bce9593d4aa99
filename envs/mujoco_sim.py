"""MuJoCo back-end of the lever task: the slower, more faithful simulator the policy is fine-tuned in."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from envs.lever_env import LeverEnv
from envs.mjcf import SCENE_XML
from envs.params import (
    ARM_JOINT_NAMES,
    END_EFFECTOR_LINK,
    GRIPPER_JOINT_NAMES,
    LEVER,
    lever_inertial,
)
from envs.randomization import Dynamics
from envs.reality import NOMINAL, RealityProfile
from envs.sim import SimState
from envs.task import TaskConfig

_JOINTS = (*ARM_JOINT_NAMES, *GRIPPER_JOINT_NAMES)
# model arrays that dynamics randomisation writes; restored to their nominal values every reset
_RANDOMISED = (
    "dof_frictionloss",
    "dof_damping",
    "body_mass",
    "body_ipos",
    "body_inertia",
    "geom_size",
    "geom_pos",
    "geom_aabb",
    "geom_rbound",
    "actuator_gainprm",
    "actuator_biasprm",
)


class MuJoCoSim:
    """OpenMANIPULATOR-X and lever in MuJoCo: XM430-like position servos, coupled fingers, lever friction."""

    def __init__(
        self,
        control_period: float = TaskConfig.control_period,
        gui: bool = False,
        reality: RealityProfile = NOMINAL,
    ):
        self.reality = reality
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
        self._lever_dof = int(lever_joint.dofadr[0])
        self._lever_link = m.body(LEVER.links[1].name).id
        self._stick, self._handle = (m.geom(f"{LEVER.links[1].name}_geom{i}").id for i in range(2))
        self._arm_actuators = [m.actuator(name).id for name in ARM_JOINT_NAMES]
        self._arm_dofs = np.array([m.joint(name).dofadr[0] for name in ARM_JOINT_NAMES])
        if reality.command_latency + reality.latency_jitter >= control_period:
            raise ValueError(
                f"reality {reality.name}: a command latency of up to "
                f"{reality.command_latency + reality.latency_jitter} s is a control period or more: give "
                "whole periods as action_delay_steps"
            )

        self._nominal = {name: getattr(m, name).copy() for name in _RANDOMISED}
        self._renderer = None
        self._viewer = None
        if gui:
            from mujoco import viewer  # needs a display; imported only when asked for

            self._viewer = viewer.launch_passive(m, self.data)

    def reset(self, lever_position, heading, lever_angle, arm_joints, gripper, dynamics=None) -> None:
        m, d = self.model, self.data
        self._apply(dynamics or Dynamics())
        mujoco.mj_resetData(m, d)
        positions = np.array([*arm_joints, gripper, gripper], dtype=float)
        d.qpos[self._qpos] = positions
        d.ctrl[:] = positions[:5]
        self._goal = None  # the targets of the last step, which hold while the next ones are late
        self.place_lever(lever_position, heading, lever_angle)

    def place_lever(self, lever_position, heading: float, lever_angle: float) -> None:
        """Put the lever base at ``lever_position`` facing ``heading``, the stick at rest at ``lever_angle``
        (the arm stays as it is)."""
        m, d = self.model, self.data
        m.body_pos[self._lever_base] = lever_position
        m.body_quat[self._lever_base] = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))
        d.qpos[self._lever_qpos] = lever_angle
        d.qvel[self._lever_dof] = 0.0
        mujoco.mj_forward(m, d)

    def _apply(self, dynamics: Dynamics) -> None:
        """This episode's lever and servo parameters, written over the nominal model."""
        m = self.model
        for name, value in self._nominal.items():
            getattr(m, name)[:] = value
        m.dof_frictionloss[self._lever_dof] = dynamics.lever_friction
        m.dof_damping[self._lever_dof] = dynamics.lever_damping
        inertial = lever_inertial(dynamics.handle_length, dynamics.lever_mass_scale)
        m.body_mass[self._lever_link] = inertial.mass
        m.body_ipos[self._lever_link] = inertial.com
        ixx, _, _, iyy, _, izz = inertial.inertia
        m.body_inertia[self._lever_link] = (ixx, iyy, izz)  # principal axes are the body's own (iquat = 1)
        half = dynamics.handle_length / 2
        m.geom_size[self._stick, 2] = half
        m.geom_pos[self._stick, 2] = half
        m.geom_aabb[self._stick, 5] = half
        m.geom_rbound[self._stick] = float(np.linalg.norm(m.geom_size[self._stick]))
        m.geom_pos[self._handle, 2] = dynamics.handle_length
        reality = self.reality
        m.dof_frictionloss[self._lever_dof] *= reality.lever_friction_scale
        m.dof_damping[self._lever_dof] *= reality.lever_damping_scale
        m.dof_frictionloss[self._arm_dofs] *= reality.joint_friction_scale
        # joint 1 holds the arm's plane: not the policy's
        stiffness = (1.0, *np.multiply(reality.servo_stiffness, dynamics.joint_gains))
        for i, own in zip(self._arm_actuators, stiffness, strict=True):
            gain = dynamics.actuator_gain_scale * own  # stiffer or softer servos, still critically damped
            m.actuator_gainprm[i, 0] *= gain
            m.actuator_biasprm[i, 1] *= gain
            m.actuator_biasprm[i, 2] *= gain**0.5

    def step(self, arm_targets, gripper_target, command_delay: float = 0.0) -> None:
        """One control period; with ``command_delay`` (s) the previous targets hold that long first, as a
        late goal position does on the servos."""
        targets = np.array([*arm_targets, gripper_target])
        late = min(round(command_delay / self.model.opt.timestep), self.substeps)
        if not (late or self.reality.backlash):
            self.data.ctrl[:5] = targets
            mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        else:  # substep by substep: when the targets arrive, the play in the gears
            held = self.data.ctrl[:5].copy() if self._goal is None else self._goal
            for substep in range(self.substeps):
                self.substep(held if substep < late else targets)
        self._goal = targets
        if self._viewer is not None:
            self._viewer.sync()

    def substep(self, targets: np.ndarray) -> None:
        """One physics step towards the servos' goal ``targets`` (joints 1-4, then the fingers), through the
        play in the gears: a servo drives only once its output has taken up the backlash."""
        d = self.data
        d.ctrl[:5] = targets
        if self.reality.backlash:
            arm = d.qpos[self._qpos[1:4]]
            error = targets[1:4] - arm
            d.ctrl[1:4] = arm + np.sign(error) * np.maximum(np.abs(error) - self.reality.backlash / 2, 0)
        mujoco.mj_step(self.model, d)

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

    def __init__(
        self,
        config: TaskConfig | None = None,
        render_mode: str | None = None,
        reality: RealityProfile = NOMINAL,
    ):
        config = config or TaskConfig()
        sim = MuJoCoSim(config.control_period, gui=render_mode == "human", reality=reality)
        super().__init__(sim, config, render_mode, reality)
