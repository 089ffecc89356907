"""Progress on stderr: one bar for the commands that build data or score many pairs, and one bar
per stage for the library's stage reports (batch, reconstruction, SfM labelling).

Only click is imported at module level (see cli/main.py); rich is imported when a bar is drawn.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

#: update(done, total)
Update = Callable[[int, int], None]


def _ignore(done: int, total: int) -> None:
    pass


@contextlib.contextmanager
def progress_bar(description: str, quiet: bool = False) -> Iterator[Update]:
    """Yields update(done, total); draws a transient bar only when stderr is a terminal."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .common import stderr_console

    console = stderr_console(quiet)
    if quiet or not console.is_terminal:
        yield _ignore
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


class RichStages:
    """The library's progress reports drawn as rich bars, one per stage."""

    def __init__(self, bars: Any):
        self.bars = bars
        self.task: Any = None

    def start(self, stage: str, total: int) -> None:
        self.task = self.bars.add_task(stage, total=total, note="")

    def update(self, note: str) -> None:
        self.bars.update(self.task, note=note)

    def advance(self) -> None:
        self.bars.advance(self.task)


def stage_bars(quiet: bool) -> Any:
    """rich bars for RichStages on stderr: one line per stage, with its note; off when quiet or piped."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .common import stderr_console

    console = stderr_console(quiet)
    return Progress(
        TextColumn("{task.description:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[note]}"),
        console=console, disable=quiet or not console.is_terminal,
    )
