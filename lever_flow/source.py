"""What code computed a result: a hash of the installed package's own files, by content.

A stage's cache key holds it (``workflow/engine.py``), as DVC keys a stage by what it depends on: an edit to
the README, the tests or the docs keeps every cached stage, an edit to any module or asset of the package
(the agent, the envs, a runner) makes its stages run again, and the same code has the same hash in a git
checkout, an editable install or a wheel. Files are named by their place in the package, not on disk.
"""

from __future__ import annotations

import hashlib
import importlib.util
from collections.abc import Iterator
from functools import cache
from pathlib import Path

PACKAGES = ("lever_flow", "envs")  # the import packages whose files compute results
ASSETS = "assets"  # a folder of data files (URDF, MJCF) a package reads, all of it hashed


def package_folder(name: str) -> Path:
    """Where package ``name`` is installed, without importing it."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(f"package {name} is not installed")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


def source_files(folders: dict[str, Path]) -> Iterator[tuple[str, Path]]:
    """(name in the package, file) for each module and asset of ``folders`` (package name -> folder)."""
    for package, folder in folders.items():
        for path in sorted(folder.rglob("*")):
            inside = path.relative_to(folder)
            if not path.is_file() or "__pycache__" in inside.parts:
                continue
            if path.suffix == ".py" or inside.parts[0] == ASSETS:
                yield f"{package}:{inside.as_posix()}", path


def content_hash_of(folders: dict[str, Path]) -> str:
    """The sha256 of the files of ``folders``, each with its name in the package."""
    digest = hashlib.sha256()
    for name, path in source_files(folders):
        data = path.read_bytes()
        digest.update(f"{name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


@cache
def source_hash() -> str:
    """The hash of the code that runs (every package of ``PACKAGES``), read once a process."""
    return content_hash_of({name: package_folder(name) for name in PACKAGES})
