"""Read a workflow file: YAML, command-line overrides, validation; every error is one line naming the file,
line and key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pydantic
import yaml

from lever_flow.workflow.errors import KeyedValueError, WorkflowError
from lever_flow.workflow.kinds import KINDS, unmet_need, unusable_need
from lever_flow.workflow.schema import Workflow

Key = tuple[str, ...]


@dataclass
class LoadedWorkflow:
    path: Path
    workflow: Workflow
    params: dict[str, Any]  # stage -> params validated by its kind (``kinds.KINDS``)
    document: dict  # the resolved YAML document, overrides applied

    def stage_params(self, name: str) -> Any:
        return self.params[name]


class _DuplicateKey(yaml.constructor.ConstructorError):
    """A mapping key given twice."""


MAX_DEPTH = 40  # nesting of a workflow file (its own is 5 deep): deeper is a hostile file, or a mistake


class _Refused(yaml.constructor.ConstructorError):
    """YAML that is valid but not a workflow file's: an alias, or nesting past ``MAX_DEPTH``."""


class _Loader(yaml.SafeLoader):
    """Safe YAML that refuses a repeated mapping key (PyYAML keeps the last one, silently), aliases (a few
    hundred bytes of nested aliases expand to gigabytes) and nesting deeper than ``MAX_DEPTH``."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise _Refused(
                problem="YAML aliases (*name) are not allowed in a workflow file: write the values out",
                problem_mark=self.peek_event().start_mark,
            )
        self._depth = getattr(self, "_depth", 0) + 1
        try:
            if self._depth > MAX_DEPTH:
                raise _Refused(
                    problem=f"nested more than {MAX_DEPTH} levels deep",
                    problem_mark=self.peek_event().start_mark,
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen = set()
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                key = self.construct_object(key_node)
                if key in seen:
                    raise _DuplicateKey(problem=f"duplicate key {key!r}", problem_mark=key_node.start_mark)
                seen.add(key)
        return super().construct_mapping(node, deep)


class _Dumper(yaml.SafeDumper):
    """Safe YAML out with every value written where it is used: the loader refuses aliases."""

    def ignore_aliases(self, data) -> bool:
        return True


def dump_workflow(document: dict) -> str:
    """A resolved workflow document as YAML that ``load_workflow`` reads back (no aliases)."""
    return yaml.dump(document, Dumper=_Dumper, sort_keys=False)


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


@dataclass
class _Origin:
    """Where each key of the resolved document came from: a line of the file, or a ``-S`` override."""

    path: Path
    lines: dict[Key, int]
    overrides: dict[Key, str] = field(default_factory=dict)  # the key an override set -> the override

    def where(self, key: Key) -> str:
        """``path -S override`` for the override that set ``key`` (or a key above it); else ``path:line`` of
        ``key`` (or of its nearest enclosing key in the file) with the overrides that set keys inside it."""
        above = [k for k in self.overrides if key[: len(k)] == k]
        if above:
            return f"{self.path} -S {self.overrides[max(above, key=len)]}"
        inside = " ".join(f"-S {o}" for k, o in self.overrides.items() if k[: len(key)] == key)
        if inside and key not in self.lines:  # the key is in the document only because of the overrides
            return f"{self.path} {inside}"
        line = _line_of(self.lines, key)
        where = f"{self.path}:{line}" if line else str(self.path)
        return f"{where} with {inside}" if inside else where


def _override(document: dict, override: str, origin: _Origin) -> None:
    """``STAGE.key.path=value`` sets ``stages.STAGE.params.key.path`` in a document whose structure has been
    validated; the value is read as YAML."""
    path, equals, raw = override.partition("=")
    keys = path.strip().split(".")
    stages = document["stages"]
    if not equals or len(keys) < 2:
        raise WorkflowError(
            f"override {override!r}: expected STAGE.key.path=value, a key inside a stage's params "
            f"(e.g. {next(iter(stages))}.agent.seed=1)"
        )
    if keys[0] not in stages:
        raise WorkflowError(
            f"override {override!r}: {keys[0]!r} is not a stage (stages: {', '.join(stages)})"
        )
    stage = stages[keys[0]]
    if stage.get("params") is None:  # an empty ``params:``
        stage["params"] = {}
    target, key = stage["params"], ("stages", keys[0], "params")
    for part in keys[1:-1]:
        target, key = target.setdefault(part, {}), (*key, part)
        if not isinstance(target, dict):
            raise WorkflowError(
                f"{origin.where(key)}: {'.'.join(key)}: not a group of parameters (got {target!r}), so "
                f"override {override!r} cannot set a key in it"
            )
    try:
        target[keys[-1]] = yaml.load(raw, _Loader)
    except yaml.YAMLError as error:
        problem = getattr(error, "problem", None) or error
        raise WorkflowError(f"override {override!r}: value is not valid YAML ({problem})") from None
    origin.overrides[(*key, keys[-1])] = override


def _error(origin: _Origin, prefix: Key, error: pydantic.ValidationError) -> WorkflowError:
    first = error.errors()[0]
    within = getattr(first.get("ctx", {}).get("error"), "key", ())  # a ``KeyedValueError``'s
    key = (*prefix, *(str(part) for part in first["loc"]), *within)
    dotted = ".".join(key) or "(document)"
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
        message = "unknown key"
    elif "input" in first and not isinstance(first["input"], dict):
        got = repr(first["input"])
        message += f" (got {got if len(got) <= 60 else got[:57] + '...'})"  # one line, even for a long value
    return WorkflowError(f"{origin.where(key)}: {dotted}: {message}")


def _validated(origin: _Origin, document: dict) -> Workflow:
    try:
        return Workflow.model_validate(document)
    except pydantic.ValidationError as error:
        raise _error(origin, (), error) from None


def load_workflow(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> LoadedWorkflow:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise WorkflowError(f"{path}: cannot read the workflow file ({error.strerror})") from None
    except UnicodeDecodeError as error:
        line = path.read_bytes()[: error.start].count(b"\n") + 1
        raise WorkflowError(
            f"{path}:{line}: not UTF-8 text (byte {error.object[error.start]:#04x})"
        ) from None
    try:
        document = yaml.load(text, _Loader)
        origin = _Origin(path, _lines(yaml.compose(text, _Loader)) if text.strip() else {})
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        invalid = "" if isinstance(error, (_DuplicateKey, _Refused)) else "not valid YAML: "
        raise WorkflowError(f"{where}: {invalid}{getattr(error, 'problem', error)}") from None
    if not isinstance(document, dict):
        raise WorkflowError(f"{path}: a workflow is a mapping with 'name' and 'stages'")
    workflow = _validated(origin, document)  # the file's own structure: overrides only set params
    _check_kinds(origin, workflow)
    _check_needed_kinds(origin, workflow)
    for override in overrides:
        _override(document, override, origin)
    if overrides:
        workflow = _validated(origin, document)
    params: dict[str, Any] = {}
    for name, stage in workflow.stages.items():
        try:
            params[name] = KINDS[stage.kind].params.model_validate(stage.params)
        except pydantic.ValidationError as error:
            raise _error(origin, ("stages", name, "params"), error) from None
    _check_against_needs(origin, workflow, params)
    return LoadedWorkflow(path, workflow, params, document)


def load_stage_params(kind: str, overrides: list[str] | tuple[str, ...], command: str) -> Any:
    """The parameters of a lone stage of ``kind`` (``lever-flow deploy``), its defaults with ``-S
    KIND.key.path=value`` overrides; bad ones are one line naming ``command`` and the override."""
    document = {"name": kind, "stages": {kind: {"kind": kind, "params": {}}}}
    origin = _Origin(Path(command), {})
    for override in overrides:
        _override(document, override, origin)
    try:
        return KINDS[kind].params.model_validate(document["stages"][kind]["params"])
    except pydantic.ValidationError as error:
        raise _error(origin, ("stages", kind, "params"), error) from None


def _check_kinds(origin: _Origin, workflow: Workflow) -> None:
    for name, stage in workflow.stages.items():
        if stage.kind not in KINDS:
            key = ("stages", name, "kind")
            raise WorkflowError(
                f"{origin.where(key)}: {'.'.join(key)}: unknown kind {stage.kind[:40]!r}; expected one of "
                f"{', '.join(KINDS)}"
            )


def _check_against_needs(origin: _Origin, workflow: Workflow, params: dict) -> None:
    """Each kind's own check of a stage against the stages it needs (``StageKind.check``)."""
    for name, stage in workflow.stages.items():
        check = KINDS[stage.kind].check
        if check is None:
            continue
        try:
            check(params[name], {n: (workflow.stages[n].kind, params[n]) for n in stage.needs})
        except KeyedValueError as error:
            key = ("stages", name, "params", *error.key)
            raise WorkflowError(f"{origin.where(key)}: {'.'.join(key)}: {error}") from None


def _check_needed_kinds(origin: _Origin, workflow: Workflow) -> None:
    """A stage needs a stage of the kind it runs on (``StageKind.needs``), and only stages of the kinds it
    uses, one of each (``StageKind.uses``): refused here, with the line, rather than after the stages
    before it have trained."""
    for name, stage in workflow.stages.items():
        kind = KINDS[stage.kind]
        key = ("stages", name, "needs")  # or the stage's line, if it has no needs
        where = f"{origin.where(key)}: {'.'.join(key)}"
        kinds = [workflow.stages[n].kind for n in stage.needs]
        if kind.needs and kind.needs not in kinds:
            raise WorkflowError(f"{where}: {unmet_need(stage.kind)}")
        if kind.uses is None:
            continue
        for need, need_kind in zip(stage.needs, kinds):
            if need_kind not in kind.uses:
                raise WorkflowError(f"{where}: {unusable_need(stage.kind, need, need_kind)}")
        for used in kind.uses:
            of_kind = [n for n, k in zip(stage.needs, kinds) if k == used]
            if len(of_kind) > 1:
                raise WorkflowError(
                    f"{where}: the {stage.kind} stage can use one {used} stage, not "
                    f"{' and '.join(map(repr, of_kind))}"
                )
