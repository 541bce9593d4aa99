"""The stage cache follows the code's content: what a README, test or cache file changes, what an agent edit
changes, and the same code installed outside git."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import ROOT
from tiny import PRETRAIN_STAGE

from lever_flow import source


def checkout_copy(tmp_path: Path) -> dict[str, Path]:
    """The package's two folders copied as a git checkout lays them out (envs/ beside lever_flow/)."""
    repo = tmp_path / "repo"
    for name in ("lever_flow", "envs"):
        shutil.copytree(ROOT / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    return {"lever_flow": repo / "lever_flow", "envs": repo / "envs"}


def test_a_readme_test_doc_or_bytecode_edit_keeps_the_source_hash(tmp_path):
    folders = checkout_copy(tmp_path)
    before = source.content_hash_of(folders)
    repo = folders["lever_flow"].parent
    (repo / "README.md").write_text("# edited\n")
    (repo / "tests").mkdir()
    (repo / "tests" / "test_new.py").write_text("def test_x():\n    pass\n")
    (repo / "docs").mkdir()
    (repo / "docs" / "new.md").write_text("more\n")
    (folders["lever_flow"] / "agent" / "__pycache__").mkdir()
    (folders["lever_flow"] / "agent" / "__pycache__" / "loss.cpython-311.pyc").write_bytes(b"\0\1")
    assert source.content_hash_of(folders) == before


@pytest.mark.parametrize(
    "edited", ["lever_flow/agent/loss.py", "envs/assets/lever_scene.xml", "envs/task.py"]
)
def test_an_edit_to_the_agent_the_envs_or_an_asset_changes_the_source_hash(tmp_path, edited):
    folders = checkout_copy(tmp_path)
    before = source.content_hash_of(folders)
    path = folders["lever_flow"].parent / edited
    path.write_text(path.read_text() + "\n")
    assert source.content_hash_of(folders) != before


def test_the_same_code_installed_outside_git_has_the_hash_it_has_in_the_checkout(tmp_path):
    """Installed as a wheel installs it (into a site folder, no .git anywhere near), in a process of its
    own."""
    project, target = tmp_path / "project", tmp_path / "site"  # built from a copy: no build/ in the checkout
    checkout_copy(project)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, project / "repo" / name)
    built = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-compile",
         "--quiet", "--target", str(target), str(project / "repo")],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert built.returncode == 0, built.stderr[-2000:]
    assert (target / "envs" / "task.py").is_file() and not (target / ".git").exists()
    installed = subprocess.run(
        [sys.executable, "-I", "-c", "import sys; sys.path.insert(0, sys.argv[1]); from lever_flow import "
         "source; print(source.package_folder('envs')); print(source.source_hash())", str(target)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert installed.returncode == 0, installed.stderr[-2000:]
    folder, key = installed.stdout.split()
    assert Path(folder) == (target / "envs").resolve()  # the copy, not this checkout
    assert key == source.content_hash_of(checkout_copy(tmp_path))


def test_a_code_change_reruns_a_train_stage_that_unchanged_code_takes_from_the_cache(
    tmp_path, monkeypatch, new_store
):
    from lever_flow.workflow import engine
    from lever_flow.workflow.loader import load_workflow

    monkeypatch.chdir(tmp_path)
    (tmp_path / "w.yaml").write_text("name: cache-code\nstages:\n" + PRETRAIN_STAGE)
    new_store(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"

    def run(code: str) -> list[str]:
        monkeypatch.setattr(source, "source_hash", lambda: code)
        said: list[str] = []
        engine.run_workflow(load_workflow(tmp_path / "w.yaml"), tracking_uri=uri, echo=said.append)
        return [line for line in said if line.startswith("pretrain:")]

    assert any("running" in line for line in run("code-a"))
    assert any("cached" in line for line in run("code-a"))
    assert any("running" in line for line in run("code-b"))
