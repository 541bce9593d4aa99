import pytest

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.pybullet_sim import LeverPyBulletEnv

BACKENDS = {"pybullet": LeverPyBulletEnv, "mujoco": LeverMuJoCoEnv}


@pytest.fixture(params=sorted(BACKENDS))
def env(request):
    """The lever env on each simulator back-end: the task must behave the same on both."""
    env = BACKENDS[request.param]()
    yield env
    env.close()
