"""Robot and lever descriptions, the lever task, and its simulated environments.

Importing ``envs`` registers ``lever_flow/LeverPyBullet-v0`` and ``lever_flow/LeverMuJoCo-v0`` with
Gymnasium. ``BACKENDS`` says what each simulator back-end is and can do; the workflow schema, the CLI and
the envs ask it.
"""

import importlib
from dataclasses import dataclass

import gymnasium

from envs.task import TaskConfig


@dataclass(frozen=True)
class Backend:
    """A simulator back-end: its Gymnasium id, its env class ("module:class", imported on demand: each pulls
    in its engine) and whether it can draw the dynamics per episode (``envs.randomization``)."""

    gym_id: str
    env: str
    randomizes: bool


BACKENDS: dict[str, Backend] = {
    "pybullet": Backend(
        "lever_flow/LeverPyBullet-v0", "envs.pybullet_sim:LeverPyBulletEnv", randomizes=False
    ),
    "mujoco": Backend("lever_flow/LeverMuJoCo-v0", "envs.mujoco_sim:LeverMuJoCoEnv", randomizes=True),
}

for _backend in BACKENDS.values():
    gymnasium.register(id=_backend.gym_id, entry_point=_backend.env, max_episode_steps=TaskConfig.horizon)


def env_class(backend: str):
    """The env class of a simulator back-end."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not one of {', '.join(BACKENDS)}")
    module, name = BACKENDS[backend].env.split(":")
    return getattr(importlib.import_module(module), name)


def check_randomization(backend: str, enabled: bool) -> None:
    """ValueError if dynamics randomisation is ``enabled`` on a back-end that cannot draw dynamics."""
    if enabled and not BACKENDS[backend].randomizes:
        able = " and ".join(f"backend {name}" for name, b in BACKENDS.items() if b.randomizes)
        raise ValueError(f"backend {backend} cannot randomise dynamics ({able} can)")
