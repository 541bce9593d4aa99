"""A SQLite store as a folder you can move: its artefacts live beside its database, and a store that was
copied or moved is refused until ``lever-flow relocate`` points its records at the artefacts beside it.

MLflow records absolute artefact locations in the database (each experiment's, each run's, each logged
model's and model version's). A copied folder's database would go on writing into, and reading from, the
original's ``mlruns/``; deleting the original would lose the copy's artefacts.
"""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path

SQLITE_PREFIX = "sqlite:///"
ARTEFACT_FOLDER = "mlruns"  # beside the database: MLflow's own default
# an experiment's name is also its artefact folder's: a path component, never "." or ".."
EXPERIMENT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
DEPLOYS_EXPERIMENT = "deploys"  # of deploys run outside any workflow (``lever-flow deploy MODEL_URI``)
MEASUREMENTS_EXPERIMENT = "arm-measurements"  # of ``lever-flow measure``
# not a workflow's: ours, and MLflow's own
RESERVED_EXPERIMENTS = (DEPLOYS_EXPERIMENT, MEASUREMENTS_EXPERIMENT, "Default")
# where MLflow's schema keeps an absolute artefact location: (table, column)
LOCATION_COLUMNS = (
    ("experiments", "artifact_location"),
    ("runs", "artifact_uri"),
    ("logged_models", "artifact_location"),
    ("model_versions", "storage_location"),
    ("model_versions", "source"),
)


class StoreMoved(Exception):
    """A SQLite store whose records point at artefacts outside its folder (it was copied or moved)."""


def database(uri: str) -> Path | None:
    """The database file of a SQLite store URI (None for any other store)."""
    return Path(uri.removeprefix(SQLITE_PREFIX)).resolve() if uri.startswith(SQLITE_PREFIX) else None


def artefact_root(db: Path) -> Path:
    """Where the artefacts of the SQLite store ``db`` belong: ``mlruns/`` beside it."""
    return db.parent / ARTEFACT_FOLDER


def experiment_location(db: Path, name: str) -> str:
    """The artefact location of a new experiment ``name`` of the store ``db``: a folder of its root."""
    if not EXPERIMENT_NAME.fullmatch(name):
        raise ValueError(f"experiment name {name!r}: letters, digits, '-', '_' and '.' only, not first")
    return str(artefact_root(db) / name)


def _recorded_root(location: str) -> Path | None:
    """The artefact root a recorded experiment location sits in (``<root>/<experiment>``); None if it is
    not a local path (a bucket, a server's proxied artefacts)."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", location) and not location.startswith("file:"):
        return None
    return Path(location.removeprefix("file://")).parent


def outside_roots(db: Path, ours: str) -> list[Path]:
    """The artefact roots, other than the one beside it, that the experiments of ``db`` holding
    lever-flow's runs (those with the tag ``ours``) record: those of the folder the store was copied or
    moved from. Other tools' experiments keep their artefacts where those tools put them."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as connection:
        rows = connection.execute(
            "SELECT DISTINCT e.artifact_location FROM experiments e "
            "JOIN runs r ON r.experiment_id = e.experiment_id "
            "JOIN tags t ON t.run_uuid = r.run_uuid AND t.key = ?",
            (ours,),
        ).fetchall()
    roots = {_recorded_root(location) for (location,) in rows if location}
    return sorted(root for root in roots if root is not None and root != artefact_root(db))


def check_in_place(db: Path, ours: str, relocate_command: str) -> None:
    """``StoreMoved`` if the store ``db`` records artefacts of lever-flow's runs (tagged ``ours``) outside
    its own folder; the message says to run ``relocate_command``."""
    roots = outside_roots(db, ours)
    if roots:
        raise StoreMoved(
            f"the store {db} records its artefacts in {roots[0]}, not beside it in {artefact_root(db)}: "
            f"it was copied or moved; `{relocate_command}` points it at its own"
        )


def relocate(db: Path, ours: str) -> tuple[list[Path], int]:
    """Rewrite the artefact locations of the store ``db`` from the roots its runs tagged ``ours`` record
    to the one beside it, in one transaction: the roots it moved from, and the rows rewritten."""
    roots = outside_roots(db, ours)
    new = str(artefact_root(db))
    changed = 0
    connection = sqlite3.connect(db, isolation_level=None, timeout=30)
    try:
        connection.execute("BEGIN IMMEDIATE")  # no other writer meanwhile; all rows or none
        tables = {name for (name,) in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        for old in map(str, roots):
            for table, column in LOCATION_COLUMNS:
                if table not in tables:
                    continue
                for prefix in (old, f"file://{old}"):
                    replacement = new if prefix == old else f"file://{new}"
                    changed += connection.execute(
                        f"UPDATE {table} SET {column} = ? || substr({column}, ?) "  # noqa: S608 (our names)
                        f"WHERE {column} = ? OR {column} LIKE ? ESCAPE '\\'",
                        (replacement, len(prefix) + 1, prefix, _like_prefix(prefix + "/")),
                    ).rowcount
        connection.execute("COMMIT")
    except BaseException:
        if connection.in_transaction:
            connection.execute("ROLLBACK")
        raise
    finally:
        connection.close()
    return roots, changed


def _like_prefix(text: str) -> str:
    """A LIKE pattern matching what starts with ``text`` (its own % and _ taken literally)."""
    return re.sub(r"([\\%_])", r"\\\1", text) + "%"
