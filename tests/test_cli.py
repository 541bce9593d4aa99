"""The console script, run as a user runs it."""

import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run(*args):
    return subprocess.run([str(BIN / "lever-flow"), *args], capture_output=True, text=True, timeout=300)


def test_help_lists_the_commands():
    result = run("--help")
    assert result.returncode == 0
    assert "oracle" in result.stdout


def test_oracle_prints_each_episodes_error():
    result = run("oracle", "--episodes", "3", "--seed", "7")
    assert result.returncode == 0, result.stderr
    rows = [line for line in result.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) == 3
    assert all(float(row.split()[4]) >= 0 for row in rows)
    assert "success rate" in result.stdout
    assert "pybullet build time" not in result.stdout + result.stderr


def test_bad_option_is_one_clear_line():
    result = run("oracle", "--start", "midair")
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "midair" in result.stderr


def test_oracle_runs_in_mujoco():
    result = run("oracle", "--backend", "mujoco", "--episodes", "2")
    assert result.returncode == 0, result.stderr
    assert "success rate" in result.stdout


def test_randomisation_outside_mujoco_is_refused_in_one_line():
    result = run("oracle", "--randomize")
    assert result.returncode == 2
    assert "needs --backend mujoco" in result.stderr and "Traceback" not in result.stderr


def test_train_resume_without_a_checkpoint_is_one_clear_line(tmp_path):
    result = run("train", "--resume", "--checkpoint", str(tmp_path / "missing.pt"))
    assert result.returncode == 2
    assert "no checkpoint at" in result.stderr and "Traceback" not in result.stderr


def test_train_help_lists_its_options():
    result = run("train", "--help")
    assert result.returncode == 0
    for option in ("--epochs", "--algorithm", "--resume", "--backend", "--lr"):
        assert option in result.stdout
