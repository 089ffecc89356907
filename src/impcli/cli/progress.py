"""A progress bar on stderr for the commands that build data or score many pairs.

Only click is imported at module level (see cli/main.py); rich is imported when a bar is drawn.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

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
