import pytest

from envs import BACKENDS, env_class


@pytest.fixture(params=sorted(BACKENDS))
def env(request):
    """The lever env on each simulator back-end: the task must behave the same on both."""
    env = env_class(request.param)()
    yield env
    env.close()


@pytest.fixture(scope="session")
def new_store(tmp_path_factory):
    """``new_store(folder)``: a new default store in ``folder``, copied from one migrated once a session
    (helpers.migrated_store), for a folder whose first command would otherwise make it (seconds of MLflow's
    migrations each). Not for the tests of making one."""
    from helpers import copy_store, migrated_store

    template = migrated_store(tmp_path_factory.mktemp("migrated"))
    return lambda folder: copy_store(template, folder)


@pytest.fixture(scope="session")
def smoke(tmp_path_factory, new_store):
    """One smoke workflow run (pretrain seed 3) in a store of its own, shared by the CLI's and the workflow's
    checks (the CLI's only read it): its directory, the workflow run's id and the finished command."""
    from helpers import SMOKE, lever_flow

    cwd = tmp_path_factory.mktemp("smoke")
    new_store(cwd)
    result = lever_flow(cwd, "run", str(SMOKE), "-S", "pretrain.agent.seed=3")
    assert result.returncode == 0, result.stderr[-2000:]
    return cwd, result.stdout.strip().splitlines()[-1].split()[-1], result
