"""Every error of the workflow engine: bad input for the user (``WorkflowError``, and ``KeyedValueError``
inside validation), a stage that failed and a workflow that was stopped (each with the run they marked)."""

from __future__ import annotations


class WorkflowError(Exception):
    """Bad input: a one-line message meant for the user."""


class KeyedValueError(ValueError):
    """A ValueError about one key inside the value validated (a stage's ``needs``, say): the loader
    reports that key and its line."""

    def __init__(self, key: tuple[str, ...], message: str):
        super().__init__(message)
        self.key = key


class StageFailed(WorkflowError):
    """A stage's ``WorkflowError``, with the workflow run (marked FAILED) and the stage it stopped."""

    def __init__(self, message: str, run_id: str, stage: str | None):
        super().__init__(message)
        self.run_id, self.stage = run_id, stage


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with the workflow run and the stage it stopped; ``workflow_marked``: the workflow run was
    marked KILLED too (not when the command only added a stage run to it)."""

    def __init__(self, run_id: str, stage: str | None, workflow_marked: bool = True):
        super().__init__()
        self.run_id, self.stage, self.workflow_marked = run_id, stage, workflow_marked


def error_line(error: BaseException) -> str:
    """An error in one line: a ``WorkflowError``'s message as it is, anything else with its type."""
    text = next(iter(str(error).strip().splitlines()), "")
    if isinstance(error, WorkflowError):
        return text
    return f"{type(error).__name__}: {text}" if text else type(error).__name__
