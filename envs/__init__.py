"""Robot and lever descriptions, the lever task, and its simulated environments.

Importing ``envs`` registers ``lever_flow/LeverPyBullet-v0`` and ``lever_flow/LeverMuJoCo-v0`` with
Gymnasium.
"""

import gymnasium

from envs.task import TaskConfig

gymnasium.register(
    id="lever_flow/LeverPyBullet-v0",
    entry_point="envs.pybullet_sim:LeverPyBulletEnv",
    max_episode_steps=TaskConfig.horizon,
)
gymnasium.register(
    id="lever_flow/LeverMuJoCo-v0",
    entry_point="envs.mujoco_sim:LeverMuJoCoEnv",
    max_episode_steps=TaskConfig.horizon,
)


BACKENDS = ("pybullet", "mujoco")


def env_class(backend: str):
    """The env class of a simulator back-end, imported on demand (each pulls in its engine)."""
    if backend == "pybullet":
        from envs.pybullet_sim import LeverPyBulletEnv

        return LeverPyBulletEnv
    if backend == "mujoco":
        from envs.mujoco_sim import LeverMuJoCoEnv

        return LeverMuJoCoEnv
    raise ValueError(f"backend={backend!r} is not one of {', '.join(BACKENDS)}")
