import pytest

from envs.pybullet_sim import LeverPyBulletEnv


@pytest.fixture
def env():
    env = LeverPyBulletEnv()
    yield env
    env.close()
