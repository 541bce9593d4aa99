"""The Gymnasium goal env of the lever task, over any ``LeverSim`` back-end."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lever_flow.envs import task
from lever_flow.envs.randomization import Dynamics, sample_dynamics
from lever_flow.envs.sim import LeverSim, SimState


class LeverEnv(gym.Env):
    """Move the lever to the goal angle (docs/spec.md). Dict observation, 4 actions in [-1, 1].

    Reset options (all optional): ``start`` ("home" | "grasp"), ``lever_angle``, ``goal`` (rad) and
    ``lever_position`` ((x, y) m) fix the episode's initial conditions instead of sampling them.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, sim: LeverSim, config: task.TaskConfig | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not one of {self.metadata['render_modes']}")
        self.sim = sim
        self.config = config or task.TaskConfig()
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
        self._delayed_action: np.ndarray | None = None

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
        self._state = self.sim.state()
        # with a one-step delay the first step applies "hold still, keep the gripper as it is"
        self._delayed_action = np.array([0.0, 0.0, 0.0, 1.0 if episode.start == "home" else -1.0])
        return self._observation(), self._info()

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        if self.dynamics.action_delay:
            action, self._delayed_action = self._delayed_action, np.asarray(action, dtype=float)
        arm_targets, gripper_target = task.joint_targets(self._state.joint_positions, action, self.config)
        self.sim.step(np.array([self.episode.heading, *arm_targets]), gripper_target)
        self._steps += 1
        self._state = self.sim.state()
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

    def _observation(self) -> dict[str, np.ndarray]:
        s = self._state
        observation = task.observation(
            s.joint_positions,
            s.joint_velocities,
            self.episode.lever_position,
            s.end_effector,
            s.lever_angle,
        )
        if self.dynamics.observation_noise:  # sensing noise on what the policy sees; rewards stay true
            noise = self.np_random.normal(0.0, self.dynamics.observation_noise, observation.shape)
            observation = (observation + noise).astype(np.float32)
        return {
            "observation": observation,
            "achieved_goal": np.array([s.lever_angle], dtype=np.float32),
            "desired_goal": np.array([self.episode.goal], dtype=np.float32),
        }

    def _info(self) -> dict:
        error = abs(self._state.lever_angle - self.episode.goal)
        return {
            "is_success": bool(error < self.config.success_threshold),
            "lever_angle_error": float(error),
        }
