"""The Gymnasium goal env of the lever task, over any ``LeverSim`` back-end."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs import task
from envs.randomization import Dynamics, jittered_latency, sample_dynamics
from envs.reality import NOMINAL, RealityProfile
from envs.sim import LeverSim, SimState


class LeverEnv(gym.Env):
    """Move the lever to the goal angle (docs/spec.md). Dict observation, 4 actions in [-1, 1].

    Reset options (all optional): ``start`` ("home" | "grasp"), ``lever_angle``, ``goal`` (rad) and
    ``lever_position`` ((x, y) m) fix the episode's initial conditions instead of sampling them.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}
    reward_range = task.REWARD_RANGE  # what compute_reward gives (the agent bounds its value targets by it)

    def __init__(
        self,
        sim: LeverSim,
        config: task.TaskConfig | None = None,
        render_mode: str | None = None,
        reality: RealityProfile = NOMINAL,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not one of {self.metadata['render_modes']}")
        self.sim = sim
        self.config = config or task.TaskConfig()
        self.reality = reality  # a held-out arm (envs/reality.py): the back-end applies its physics
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1 / self.config.control_period)}
        unbounded = {"low": -np.inf, "high": np.inf, "dtype": np.float32}
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(shape=(task.OBSERVATION_SIZE,), **unbounded),
                "achieved_goal": spaces.Box(shape=(1,), **unbounded),
                "desired_goal": spaces.Box(shape=(1,), **unbounded),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(task.ACTION_SIZE,), dtype=np.float32)
        self.episode: task.Episode | None = None
        self.dynamics = Dynamics()
        self._steps = 0
        self._state: SimState | None = None
        self._lever_angle = 0.0
        self._delayed_actions: list[np.ndarray] = []  # applied one step late each (oldest first)

    @property
    def horizon(self) -> int:
        """Steps per episode (episodes always run this long)."""
        return self.config.horizon

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """Vectorised sparse reward, as HER needs it."""
        return task.compute_reward(achieved_goal, desired_goal, self.config.success_threshold)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode = self.episode = task.sample_episode(self.np_random, self.config, options)
        self.dynamics = sample_dynamics(self.np_random, self.config.randomization)
        arm, gripper = task.initial_joints(episode)
        if episode.start == "home":
            arm = arm + np.array([0.0, *self.dynamics.home_pose_offset])
        self.sim.reset(
            episode.lever_position, episode.heading, episode.lever_angle, arm, gripper, self.dynamics
        )
        self._steps = 0
        self._measure()
        # a delayed episode's first steps apply "hold still, keep the gripper as it is"
        hold = np.array([0.0, 0.0, 0.0, 1.0 if episode.start == "home" else -1.0])
        self._delayed_actions = [hold] * (self.dynamics.action_delay + self.reality.action_delay_steps)
        return self._observation(), self._info()

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        if self._delayed_actions:
            self._delayed_actions.append(np.asarray(action, dtype=float))
            action = self._delayed_actions.pop(0)
        arm_targets, gripper_target = task.joint_targets(self._state.joint_positions, action, self.config)
        targets = np.array([self.episode.heading, *arm_targets])
        delay = self._command_delay()
        if delay:
            self.sim.step(targets, gripper_target, command_delay=delay)
        else:
            self.sim.step(targets, gripper_target)
        self._steps += 1
        self._measure()
        obs = self._observation()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"]))
        truncated = self._steps >= self.config.horizon
        return obs, reward, False, truncated, self._info()

    def render(self):
        if self.render_mode == "rgb_array":
            return self.sim.render(640, 480)
        return None

    def close(self):
        self.sim.close()

    def _command_delay(self) -> float:
        """How late this step's goal positions arrive (s): the arm's latency and the episode's, jittered."""
        return jittered_latency(
            self.reality.command_latency + self.dynamics.command_latency,
            self.reality.latency_jitter + self.dynamics.latency_jitter,
            self.np_random,
        )

    def _measure(self) -> None:
        """Read the back-end's state, and the lever's angle as its sensor reports it: on the arm the sensor
        is the only judge of where the lever is, so the reward and success see that reading too."""
        self._state = self.sim.state()
        self._lever_angle = self._state.lever_angle
        reality, count = self.reality, self.reality.lever_count or self.dynamics.lever_count
        if reality.lever_gain_error or reality.lever_noise:
            self._lever_angle = reality.lever_signal(self._lever_angle, self.np_random)
        if count:
            self._lever_angle = round(self._lever_angle / count) * count

    def _observation(self) -> dict[str, np.ndarray]:
        s = self._state
        observation = task.observation(
            s.joint_positions,
            s.joint_velocities,
            self.episode.lever_position,
            s.end_effector,
            self._lever_angle,
        )
        if self.dynamics.observation_noise:  # sensing noise on what the policy sees; rewards stay true
            noise = self.np_random.normal(0.0, self.dynamics.observation_noise, observation.shape)
            observation = (observation + noise).astype(np.float32)
        return {
            "observation": observation,
            "achieved_goal": np.array([self._lever_angle], dtype=np.float32),
            "desired_goal": np.array([self.episode.goal], dtype=np.float32),
        }

    def _info(self) -> dict:
        error = abs(self._lever_angle - self.episode.goal)
        return {
            "is_success": bool(task.success(error, self.config.success_threshold)),
            "lever_angle_error": float(error),
        }
