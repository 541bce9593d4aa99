"""The benchmark scripts (run by hand, not in CI) import, and refuse a count of nothing in one line."""

import importlib
import sys
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def benchmark(name: str, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # as `python benchmarks/<name>.py` sees its siblings
    return importlib.import_module(name)


@pytest.mark.parametrize("name", sorted(p.stem for p in BENCHMARKS.glob("*.py")))
def test_every_benchmark_script_imports_with_a_main(name, monkeypatch):
    assert callable(benchmark(name, monkeypatch).main)


@pytest.mark.parametrize(
    "name, option", [("train_pybullet", "--seeds"), ("train_pybullet", "--epochs"), ("transfer", "--seeds")]
)
def test_a_count_of_nothing_is_refused_in_one_line(name, option, monkeypatch, capsys):
    main = benchmark(name, monkeypatch).main
    monkeypatch.setattr(sys, "argv", [f"{name}.py", option, "0"])
    with pytest.raises(SystemExit) as exited:
        main()
    assert exited.value.code == 2
    assert f"argument {option}: '0' is not a whole number of at least 1" in capsys.readouterr().err


def test_the_hand_written_loop_collects_what_torchrls_collector_does(monkeypatch):
    """``loop_floor.py`` compares the two collectors' cost: they must collect the same episodes."""
    import functools

    from envs.pybullet_sim import LeverPyBulletEnv
    from envs.task import TaskConfig
    from lever_flow.agent.agent import make_agent
    from lever_flow.agent.config import AgentConfig, CollectorConfig
    from lever_flow.agent.loop import as_episodes, make_collector

    loop_floor = benchmark("loop_floor", monkeypatch)
    make_env = functools.partial(LeverPyBulletEnv, TaskConfig(grasp_start_probability=0.5, horizon=20))
    # no exploration noise: the two draw their noise differently, the policy's own actions are the same
    agent = make_agent(make_env(), AgentConfig(noise_eps=0.0, random_eps=0.0))
    batches = []
    for collector in (
        make_collector(make_env, agent, CollectorConfig()),
        loop_floor.HandWrittenCollector(make_env, agent, CollectorConfig()),
    ):
        collector.set_seed(7)
        batches.append(as_episodes(next(iter(collector)), agent.horizon))
        collector.shutdown()
    torchrl, hand_written = batches
    assert hand_written.shape == torchrl.shape == (2, 20)
    assert set(hand_written.keys(True, True)) == set(torchrl.keys(True, True))
    for key in torchrl.keys(True, True):
        assert torch.equal(hand_written.get(key), torchrl.get(key)), key
    assert len(set(torchrl.get(("next", "achieved_goal"))[:, -1, 0].tolist())) == 2  # two distinct episodes
