"""Errors a user can act on: one line naming the file and the problem, exit code 2."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input from the user: a missing folder, a malformed manifest or capture."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class StageError(Exception):
    """A stage raised an unexpected error; carries which stage and subject."""

    def __init__(self, stage: str, subject: str, cause: BaseException) -> None:
        self.stage, self.subject, self.cause = stage, subject, cause
        super().__init__(f"stage {stage} failed on {subject}: {type(cause).__name__}: {cause}")
