"""The benchmark scripts (run by hand, not in CI) import, and refuse a count of nothing in one line."""

import importlib
import sys
from pathlib import Path

import pytest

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
