"""Read a workflow file: YAML, command-line overrides, validation; every error is one line naming the file,
line and key."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pydantic
import yaml

from lever_flow.workflow.kinds import KINDS
from lever_flow.workflow.schema import Workflow

Key = tuple[str, ...]


class WorkflowError(Exception):
    """Bad input: a one-line message meant for the user."""


@dataclass
class LoadedWorkflow:
    path: Path
    workflow: Workflow
    params: dict[str, Any]  # stage -> params validated by its kind (``kinds.KINDS``)
    document: dict  # the resolved YAML document, overrides applied

    def stage_params(self, name: str) -> Any:
        return self.params[name]


def _lines(node: yaml.Node, key: Key = (), out: dict[Key, int] | None = None) -> dict[Key, int]:
    """Line (1-based) of every mapping key in a composed YAML document."""
    out = {} if out is None else out
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            child = (*key, str(key_node.value))
            out[child] = key_node.start_mark.line + 1
            _lines(value_node, child, out)
    return out


def _line_of(lines: dict[Key, int], key: Key) -> int | None:
    for end in range(len(key), 0, -1):
        if key[:end] in lines:
            return lines[key[:end]]
    return None


def _override(document: dict, override: str) -> None:
    """``STAGE.key.path=value`` sets ``stages.STAGE.params.key.path`` in a document whose structure has been
    validated; the value is read as YAML."""
    if "=" not in override:
        raise WorkflowError(f"override {override!r}: expected STAGE.key.path=value")
    path, raw = override.split("=", 1)
    keys = path.strip().split(".")
    stages = document["stages"]
    if len(keys) < 2 or keys[0] not in stages:
        known = ", ".join(stages) or "none"
        raise WorkflowError(f"override {override!r}: {keys[0]!r} is not a stage (stages: {known})")
    stage = stages[keys[0]]
    if stage.get("params") is None:  # an empty ``params:``
        stage["params"] = {}
    target = stage["params"]
    for key in keys[1:-1]:
        target = target.setdefault(key, {})
        if not isinstance(target, dict):
            raise WorkflowError(f"override {override!r}: {key!r} is not a group of parameters")
    try:
        target[keys[-1]] = yaml.safe_load(raw)
    except yaml.YAMLError as error:
        raise WorkflowError(f"override {override!r}: value is not valid YAML ({error})") from None


def _where(path: Path, lines: dict[Key, int], key: Key) -> str:
    """``path:line`` of ``key`` (or of its nearest enclosing key in the file), else ``path``."""
    line = _line_of(lines, key)
    return f"{path}:{line}" if line else str(path)


def _error(path: Path, lines: dict[Key, int], prefix: Key, error: pydantic.ValidationError) -> WorkflowError:
    first = error.errors()[0]
    key = (*prefix, *(str(part) for part in first["loc"]))
    where = _where(path, lines, key)
    dotted = ".".join(key) or "(document)"
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
        message = "unknown key"
    elif "input" in first and not isinstance(first["input"], dict):
        message += f" (got {first['input']!r})"
    return WorkflowError(f"{where}: {dotted}: {message}")


def _validated(path: Path, lines: dict[Key, int], document: dict) -> Workflow:
    try:
        return Workflow.model_validate(document)
    except pydantic.ValidationError as error:
        raise _error(path, lines, (), error) from None


def load_workflow(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> LoadedWorkflow:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise WorkflowError(f"{path}: cannot read the workflow file ({error.strerror})") from None
    try:
        document = yaml.safe_load(text)
        lines = _lines(yaml.compose(text)) if text.strip() else {}
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise WorkflowError(f"{where}: not valid YAML: {getattr(error, 'problem', error)}") from None
    if not isinstance(document, dict):
        raise WorkflowError(f"{path}: a workflow is a mapping with 'name' and 'stages'")
    workflow = _validated(path, lines, document)  # the file's own structure: overrides only set params
    for override in overrides:
        _override(document, override)
    if overrides:
        workflow = _validated(path, lines, document)
    params: dict[str, Any] = {}
    for name, stage in workflow.stages.items():
        kind = KINDS.get(stage.kind)
        if kind is not None:
            try:
                params[name] = kind.params.model_validate(stage.params)
            except pydantic.ValidationError as error:
                raise _error(path, lines, ("stages", name, "params"), error) from None
        else:
            params[name] = stage.params
    _check_explained_episodes(path, lines, workflow, params)
    return LoadedWorkflow(path, workflow, params, document)


def _check_explained_episodes(path: Path, lines: dict[Key, int], workflow: Workflow, params: dict) -> None:
    """An explain stage's episodes must be among those its deploy stage runs: refused here, with the line,
    rather than after the workflow's training."""
    for name, stage in workflow.stages.items():
        if stage.kind != "explain":
            continue
        explain = params[name]
        for need in stage.needs:
            if workflow.stages[need].kind != "deploy":
                continue
            count = len(params[need].episodes)
            for key, episodes in (
                ("explained_episode", [explain.explained_episode]),
                ("background_episodes", explain.background_episodes or []),
            ):
                beyond = [i for i in episodes if i >= count]
                if beyond:
                    dotted = ("stages", name, "params", key)
                    raise WorkflowError(
                        f"{_where(path, lines, dotted)}: {'.'.join(dotted)}: episode {beyond[0]} is not "
                        f"among the {count} episodes (0-{count - 1}) of deploy stage {need!r}"
                    )
