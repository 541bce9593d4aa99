"""A tiny goal env with no physics engine: move a point to a goal in the plane. Learning tests use it."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class PointGoalEnv(gym.Env):
    """Observation: the point (2); achieved goal: the point; desired goal: the target. Sparse reward."""

    horizon = 20
    reward_range = (-1.0, 0.0)
    step_size = 0.2
    threshold = 0.1
    extent = 0.5  # points and goals start in [-extent, extent]^2: a few full steps apart at most

    def __init__(self):
        box = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance >= self.threshold).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.point = self.np_random.uniform(-self.extent, self.extent, 2).astype(np.float32)
        self.goal = self.np_random.uniform(-self.extent, self.extent, 2).astype(np.float32)
        self.steps = 0
        return self._obs(), self._info()

    def step(self, action):
        self.point = np.clip(self.point + self.step_size * np.clip(action, -1, 1), -1, 1).astype(np.float32)
        self.steps += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"]))
        return obs, reward, False, self.steps >= self.horizon, self._info()

    def _obs(self):
        return {
            "observation": self.point.copy(),
            "achieved_goal": self.point.copy(),
            "desired_goal": self.goal.copy(),
        }

    def _info(self):
        return {"is_success": bool(np.linalg.norm(self.point - self.goal) < self.threshold)}
