"""The house's rooms: lower rooms never import higher ones, and no two modules import each other."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("envs", "lever_flow")  # each the folder it names


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Every module of envs/ and lever_flow/ -> the modules of those packages it imports (anywhere in it;
    ``from package import module`` imports the module, not the package)."""
    paths = {_module_name(p): p for package in PACKAGES for p in (ROOT / package).rglob("*.py")}
    graph = {}
    for name, path in paths.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                submodules = {f"{node.module}.{a.name}" for a in node.names} & paths.keys()
                found.update(submodules or {node.module})
        graph[name] = found & paths.keys()
    return graph


GRAPH = _imports()


@pytest.mark.parametrize(
    "room, forbidden",
    [
        ("envs", ("lever_flow",)),  # the task and its simulators: the lowest room
        (
            "lever_flow.agent",
            ("lever_flow.episodes", "lever_flow.explain", "lever_flow.tracking", "lever_flow.workflow"),
        ),
        ("lever_flow.episodes", ("lever_flow.workflow", "lever_flow.explain")),
        ("lever_flow.explain", ("lever_flow.workflow",)),
    ],
)
def test_a_lower_room_imports_nothing_of_the_rooms_above_it(room, forbidden):
    inside = {
        name: imported for name, imported in GRAPH.items() if name == room or name.startswith(room + ".")
    }
    assert inside, f"no modules in {room}"
    upward = sorted(
        f"{name} imports {m}"
        for name, imported in inside.items()
        for m in imported
        if m.startswith(forbidden)
    )
    assert upward == []


def test_no_two_modules_import_each_other():
    pairs = sorted(
        f"{a} <-> {b}" for a, imported in GRAPH.items() for b in imported if a < b and a in GRAPH.get(b, ())
    )
    assert pairs == []


def test_the_root_cli_runs_from_a_bare_checkout_importing_the_checkout_s_own_files(tmp_path):
    """Every import path is the file it names: a copy of the checkout, never installed, runs its own
    ``cli.py`` on its own ``lever_flow/`` and ``envs/``."""
    for name in PACKAGES:
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "cli.py", tmp_path / "cli.py")
    where = "import envs, lever_flow.cli; print(envs.__file__, lever_flow.cli.__file__)"
    imported = subprocess.run([sys.executable, "-c", where], cwd=tmp_path, capture_output=True, text=True)
    assert imported.returncode == 0, imported.stderr[-2000:]
    assert all(Path(f).is_relative_to(tmp_path) for f in imported.stdout.split())
    helped = subprocess.run(
        [sys.executable, "cli.py", "--help"], cwd=tmp_path, capture_output=True, text=True
    )
    assert helped.returncode == 0 and "Usage" in helped.stdout, helped.stderr[-2000:]
