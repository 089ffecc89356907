"""One batch at a time per output folder.

Two runs on one folder would compute everything twice and delete each other's failure log.
`output_lock` takes an exclusive `flock` on `OUT/.lock` and writes the holder's process id
into it, so that a second run can say who holds the folder. The operating system drops the
lock when the process ends, however it ends (a crash or SIGKILL included), so a stale lock
file never blocks a later run. The lock is re-entrant within a process: `run_batch` and the
`extract` / `match` it is made of can each take it.

Where `fcntl` does not exist (Windows), no lock is taken.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path
from typing import Iterator

from ..errors import ImpError

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = ".lock"

# Folders this process holds: resolved path -> (file descriptor, depth of nesting).
_held: dict[Path, tuple[int, int]] = {}
_guard = threading.Lock()


def _holder(fd: int) -> str:
    """Who holds the lock, as written in the file by the holder."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 64).decode("ascii", "replace").strip()
    return f"process {text}" if text.isdigit() else "another process"


def _acquire(folder: Path) -> int:
    """A descriptor of `folder`/.lock holding the lock, with this process's id written in it."""
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise ImpError(
            f"{folder} is in use by another batch ({holder}); wait for it to end or use another output folder"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode("ascii"))
    return fd


@contextlib.contextmanager
def output_lock(folder: str | os.PathLike[str]) -> Iterator[None]:
    """Hold `folder` (which must exist) for this process; ImpError naming the holder if taken."""
    if fcntl is None:
        yield
        return
    key = Path(folder).resolve()
    with _guard:
        fd, depth = _held.get(key) or (_acquire(Path(folder)), 0)
        _held[key] = (fd, depth + 1)
    try:
        yield
    finally:
        with _guard:
            fd, depth = _held.pop(key)
            if depth > 1:
                _held[key] = (fd, depth - 1)
            else:
                os.close(fd)  # closing the descriptor releases the lock
