"""Helpers the tests share: the CLI as a user runs it and its store, the tiny workflow files, HER's
coded episodes. Test modules import from here, never from each other."""

import os
import subprocess
import sys
from pathlib import Path

import torch
from mlflow.tracking import MlflowClient
from tensordict import TensorDict
from tiny import DEPLOY_STAGE, PRETRAIN_STAGE

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "workflows" / "smoke.yaml"
BIN = Path(sys.executable).parent


def clean_env() -> dict[str, str]:
    """This process's environment without MLflow's variables: the CLI then uses the store in its cwd."""
    return {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}


def lever_flow(cwd: Path, *args: str, timeout: float = 600):
    """The CLI as a user runs it, in ``cwd``, on the default store there."""
    return subprocess.run(
        [str(BIN / "lever-flow"), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=clean_env(),
    )


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{cwd / 'mlflow.db'}")


def runs_of(cwd: Path):
    c = client(cwd)
    return [run for e in c.search_experiments() for run in c.search_runs([e.experiment_id])]


def assert_refused(tmp_path, monkeypatch, content, overrides, message, command) -> None:
    """``lever-flow COMMAND FILE -S ...`` on a workflow file holding ``content``, run in this process in
    ``tmp_path`` (its default store): refused in one line holding ``message``, exit 2, nothing on stdout."""
    from typer.testing import CliRunner

    from lever_flow.cli import app

    monkeypatch.chdir(tmp_path)
    for name in [name for name in os.environ if name.startswith("MLFLOW_")]:
        monkeypatch.delenv(name)
    workflow = tmp_path / "bad.yaml"
    workflow.write_text(content)
    args = [command[0], str(workflow), *command[1:]]
    for override in overrides:
        args += ["-S", override]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, (result.exception, result.output)  # an uncaught error would be exit 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and result.stdout == "", result.output


PRETRAIN = "name: tiny\nstages:\n" + PRETRAIN_STAGE
# ...then one short episode on the emulator (or on a serial port that is not there)
TINY = PRETRAIN + DEPLOY_STAGE + "      hardware: {dynamixel_port: /dev/ttyNOTHERE}\n"


def tiny(cwd, text: str = TINY):
    path = cwd / "tiny.yaml"
    path.write_text(text)
    return str(path)


T = 10


def coded_episodes(first_id: int, count: int) -> TensorDict:
    """Episodes whose entries say where they come from: observation = (episode, t); the achieved goal of
    state t is episode * 1000 + t, so a goal tells its episode and time; real goals are -1."""
    episode = torch.arange(first_id, first_id + count, dtype=torch.float32).view(-1, 1, 1).expand(count, T, 1)
    time = torch.arange(T, dtype=torch.float32).view(1, -1, 1).expand(count, T, 1)
    return TensorDict(
        {
            "observation": torch.cat([episode, time], -1),
            "achieved_goal": episode * 1000 + time,
            "desired_goal": -torch.ones(count, T, 1),
            "action": torch.zeros(count, T, 2),
            "next": {
                "observation": torch.cat([episode, time + 1], -1),
                "achieved_goal": episode * 1000 + time + 1,
                "desired_goal": -torch.ones(count, T, 1),
                "reward": torch.full((count, T, 1), 7.0),
                "done": (time == T - 1).bool(),
                "terminated": torch.zeros(count, T, 1, dtype=torch.bool),
            },
        },
        batch_size=[count, T],
    )


def exact_match(achieved, desired):
    return -(achieved != desired).float()
