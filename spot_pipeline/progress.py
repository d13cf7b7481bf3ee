"""Progress for long work: stages call `track(...)`; the runner decides where it is shown."""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

T = TypeVar("T")
_active: contextvars.ContextVar[tuple[Progress, int] | None] = contextvars.ContextVar(
    "spot_progress", default=None
)


class RateColumn(ProgressColumn):
    """Items per second with the task's unit, e.g. `12.3 frames/s`."""

    def render(self, task: Task) -> Text:
        """Render the current speed."""
        unit = task.fields.get("unit", "it")
        speed = task.finished_speed or task.speed
        return Text("" if speed is None else f"{speed:6.1f} {unit}/s", style="cyan")


def make_progress(console: Console | None = None) -> Progress:
    """The project's progress display: label, bar, count, rate, elapsed and remaining time."""
    return Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console or Console(stderr=True),
        transient=False,
    )


@contextlib.contextmanager
def reporting_to(progress: Progress, task_id: int) -> Iterator[None]:
    """Route `track` calls in this context to a row of an existing progress display."""
    token = _active.set((progress, task_id))
    try:
        yield
    finally:
        _active.reset(token)


def track(
    items: Iterable[T],
    total: int | None = None,
    unit: str = "frames",
    description: str | None = None,
) -> Iterator[T]:
    """Iterate items while reporting progress to the runner's display (or a display of its own)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    active = _active.get()
    if active is None:
        with make_progress() as progress:
            task_id = progress.add_task(description or "working", total=total, unit=unit)
            for item in items:
                yield item
                progress.advance(task_id)
        return
    progress, task_id = active
    progress.reset(task_id, total=total, unit=unit)
    if description:
        progress.update(task_id, description=description)
    for item in items:
        yield item
        progress.advance(task_id)
