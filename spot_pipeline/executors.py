"""Executors run the missing stage runs; the runner hands them jobs with dependencies."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from spot_pipeline.errors import InputError


@dataclass(frozen=True)
class Job:
    """One unit of work: call `fn` once every job in `deps` has succeeded."""

    id: str
    deps: tuple[str, ...]
    fn: Callable[[], Any]


@dataclass
class JobResult:
    """What became of a job: `ok`, `failed` (with the error) or `skipped` (a dependency failed)."""

    status: str
    value: Any = None
    error: BaseException | None = None


class Executor(Protocol):
    """Runs jobs given in dependency order, honouring their dependencies."""

    def execute(self, jobs: Sequence[Job]) -> dict[str, JobResult]:
        """Run every job whose dependencies succeed; return a result per job id."""
        ...


class SerialExecutor:
    """Runs jobs one after another in the order given, skipping those whose inputs failed."""

    def execute(self, jobs: Sequence[Job]) -> dict[str, JobResult]:
        """Run jobs in order in this process."""
        results: dict[str, JobResult] = {}
        for job in jobs:
            if any(results.get(d, JobResult("ok")).status != "ok" for d in job.deps):
                results[job.id] = JobResult("skipped")
                continue
            try:
                results[job.id] = JobResult("ok", job.fn())
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # reported by the runner, one line per failed job
                results[job.id] = JobResult("failed", error=exc)
        return results


EXECUTORS: dict[str, Callable[[], Executor]] = {"serial": SerialExecutor}


def make_executor(name: str) -> Executor:
    """An executor by name."""
    if name not in EXECUTORS:
        raise InputError(None, f"--executor {name}: unknown (known: {', '.join(EXECUTORS)})")
    return EXECUTORS[name]()
