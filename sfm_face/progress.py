"""Progress reporting: a separate channel from logging.

Stage functions take an optional :class:`Progress`; the default reports nothing (library and
notebook use), the CLI passes :class:`RichProgress` which draws rich progress bars.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


class Task:
    """Handle of one running task; ``advance`` moves its bar."""

    def advance(self, amount: float = 1.0) -> None:  # noqa: B027 - deliberately a no-op
        """Count ``amount`` more units done."""

    def update(self, *, total: float | None = None, description: str | None = None) -> None:  # noqa: B027
        """Change the total or the description."""


class Progress:
    """Silent progress: tasks are accepted and ignored."""

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        yield Task()


class _RichTask(Task):
    def __init__(self, progress: Any, task_id: Any) -> None:
        self._progress = progress
        self._id = task_id

    def advance(self, amount: float = 1.0) -> None:
        self._progress.advance(self._id, amount)

    def update(self, *, total: float | None = None, description: str | None = None) -> None:
        kwargs: dict[str, Any] = {}
        if total is not None:
            kwargs["total"] = total
        if description is not None:
            kwargs["description"] = description
        self._progress.update(self._id, **kwargs)


class RichProgress(Progress):
    """Progress bars drawn with rich on stderr, one per task, kept when done."""

    def __init__(self, console: Any | None = None) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as _Progress

        self._progress = _Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        )

    def __enter__(self) -> RichProgress:
        self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.stop()

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        task_id = self._progress.add_task(description, total=total)
        try:
            yield _RichTask(self._progress, task_id)
        except BaseException as exc:  # a failed or interrupted stage: its bar stays where it stopped, and says so
            word = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
            self._progress.update(task_id, description=f"{description} [red]({word})[/]")
            raise
        t = self._progress.tasks[[x.id for x in self._progress.tasks].index(task_id)]
        if t.total is not None:
            self._progress.update(task_id, completed=t.total)
