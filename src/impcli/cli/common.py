"""What the commands share: matcher options, intrinsics parsing, consoles, error handling.

Only click is imported at module level: `imp --version` and `imp --help` import every command
module, and must stay fast. numpy, torch and the library are imported inside functions.
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import signal
import sys
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, NoReturn, Sequence, TypeVar

import click

from ..pipeline.options import MatcherOptions

if TYPE_CHECKING:
    from dataclasses import Field

    import numpy as np
    from rich.console import Console

    from ..pipeline.matcher import Matcher

F = TypeVar("F", bound=Callable[..., Any])

#: Exit statuses. 1 is an error; 2 means a batch finished but some pairs failed.
EXIT_ERROR = 1
EXIT_PARTIAL = 2
EXIT_INTERRUPTED = 130

#: Set to 1 to see the traceback of an error instead of its one-line message.
DEBUG_ENV = "IMPCLI_DEBUG"


# --- errors ------------------------------------------------------------------------------------


def fail(message: str, code: int = EXIT_ERROR) -> NoReturn:
    """Print `Error: message` on stderr (its first line only) and exit with `code`."""
    lines = str(message).strip().splitlines() or ["unknown error"]
    click.echo(f"Error: {lines[0]}", err=True)
    sys.exit(code)


def _describe_os_error(exc: OSError) -> str:
    """'No such file or directory: out/x.json' rather than '[Errno 2] ...'."""
    if exc.strerror and exc.filename:
        return f"{exc.strerror}: {exc.filename}"
    return str(exc) or type(exc).__name__


def user_errors(func: F) -> F:
    """Turn the errors a user can cause into one `Error: ...` line and exit status 1.

    ImpError is the library's error for bad input; OSError covers unwritable output paths and
    full disks. Anything else is a bug and keeps its traceback, so that it gets reported.
    """

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from ..errors import ImpError

        try:
            return func(*args, **kwargs)
        except (ImpError, OSError) as exc:
            if os.environ.get(DEBUG_ENV):
                raise
            fail(_describe_os_error(exc) if isinstance(exc, OSError) else str(exc))
        except KeyboardInterrupt:
            fail("interrupted", EXIT_INTERRUPTED)

    return wrapper  # type: ignore[return-value]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Let `kill` stop the run like Ctrl-C does: between writes, with a message."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# --- consoles ----------------------------------------------------------------------------------


def stdout_console() -> "Console":
    """Console for results. No markup or highlighting: paths may contain '[' and ']'."""
    from rich.console import Console

    return Console(highlight=False, markup=False, soft_wrap=True)


def stderr_console(quiet: bool = False) -> "Console":
    """Console for progress and notes, silenced by --quiet."""
    from rich.console import Console

    return Console(stderr=True, highlight=False, markup=False, quiet=quiet)


class _Silent:
    """Stands in for a rich Status where nothing may be drawn."""

    def update(self, *args: Any, **kwargs: Any) -> None:
        pass


@contextlib.contextmanager
def spinner(message: str, quiet: bool = False) -> Iterator[Any]:
    """A transient status line on stderr, only when stderr is a terminal and not --quiet.

    Yields an object with `update(message)`.
    """
    console = stderr_console(quiet)
    if quiet or not console.is_terminal:
        yield _Silent()
        return
    with console.status(message, spinner="dots") as status:
        yield status


# --- matcher options ---------------------------------------------------------------------------
# Built from MatcherOptions' fields: an option is declared there once (default, range, choices,
# help) and every matching command gets it here.


def _option_type(f: "Field[Any]", base: type) -> Any:
    meta = f.metadata
    choices = meta["cli_choices"] or meta["choices"]
    if choices is not None:
        return click.Choice(choices)
    low, high = meta["minimum"], meta["maximum"]
    if base is int:
        return click.IntRange(min=low, max=high) if low is not None or high is not None else int
    if base is float:
        if low is None and high is None:
            return float
        return click.FloatRange(min=low, max=high, min_open=meta["min_open"])
    return str


def _click_option(f: "Field[Any]", base: type, default: Any) -> Callable[[F], F]:
    """The click option of one MatcherOptions field; its keyword argument is the field's name."""
    name = "--" + f.name.replace("_", "-")
    help_text = f.metadata["help"]
    if base is bool:
        if default is None:  # three states: on, off, or the mode's choice
            return click.option(f"{name}/--no-{name[2:]}", f.name, default=None, help=help_text)
        if default:
            return click.option(f"--no-{name[2:]}", f.name, is_flag=True, flag_value=False, default=True,
                                help=f.metadata["off_help"] or help_text)
        return click.option(name, f.name, is_flag=True, flag_value=True, default=False, help=help_text)
    return click.option(name, f.name, type=_option_type(f, base), default=default,
                        show_default=default is not None, metavar=f.metadata["metavar"], help=help_text)


def _field_base_types() -> dict[str, type]:
    """Each field's type without None: `int | None` -> int."""
    import types
    import typing

    base: dict[str, type] = {}
    for name, hint in typing.get_type_hints(MatcherOptions).items():
        args = [a for a in typing.get_args(hint) if a is not type(None)] if isinstance(hint, types.UnionType) else [hint]
        base[name] = args[0]
    return base


def matcher_options(func: F | None = None, *, only: Sequence[str] | None = None,
                    defaults: Mapping[str, Any] | None = None) -> Any:
    """Add MatcherOptions' fields to a command as options (keyword arguments named as the fields).

    `only` picks some fields (a command whose other settings come from elsewhere); `defaults`
    overrides a field's command-line default. Usable bare (`@matcher_options`) or called.
    """
    def decorate(f: F) -> F:
        base = _field_base_types()
        chosen = [x for x in fields(MatcherOptions) if only is None or x.name in only]
        for spec in reversed(chosen):
            default = (defaults or {}).get(spec.name, spec.metadata["cli_default"])
            f = _click_option(spec, base[spec.name], default)(f)
        return f

    return decorate(func) if func is not None else decorate


#: The keyword arguments `matcher_options` adds to a command: every MatcherOptions field.
MATCHER_KEYS = tuple(f.name for f in fields(MatcherOptions))


def pop_matcher_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Take the matcher options out of a command's keyword arguments (field name -> value)."""
    return {key: kwargs.pop(key) for key in MATCHER_KEYS if key in kwargs}


def build_matcher(options: dict[str, Any] | MatcherOptions) -> "Matcher":
    """A Matcher from the values of `matcher_options` (ImpError for bad weights or devices)."""
    from ..pipeline.matcher import Matcher

    if not isinstance(options, MatcherOptions):
        options = MatcherOptions(**options)
    return Matcher(options)  # it sets torch's and OpenCV's threads (devices.set_threads)


def check_output_path(path: str | None, option: str) -> None:
    """Fail before the work, not after it, when an output file cannot be created."""
    from ..errors import ImpError

    if not path:
        return
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if target.is_dir():
        raise ImpError(f"{option}: {path} is a directory; give a file name")
    if not folder.is_dir():
        raise ImpError(f"{option}: cannot write {path}: folder {folder} does not exist")


# --- intrinsics --------------------------------------------------------------------------------


#: What a value of numbers for --K0 / --K1 may contain; anything else is taken for a file name.
_NUMBERS = re.compile(r"[\s,0-9eE.+\-naNifINF]*")


def parse_intrinsics(value: str, option: str) -> "np.ndarray":
    """A 3x3 K from "fx,fy,cx,cy", nine numbers, or a text file holding a 3x3 matrix.

    A value naming an existing file is read as a file; anything else must be numbers.
    """
    from ..errors import ImpError
    from ..geometry.pose import intrinsics_from_string
    from ..io.text import read_text, user_path

    path = user_path(value)
    text = value
    if path.is_file():
        try:
            text = read_text(path, "intrinsics file")
        except ImpError as exc:
            raise ImpError(f"{option}: {exc}") from None
        # numpy's text format allows '#' comments; keep only the numbers.
        text = " ".join(line.split("#", 1)[0] for line in text.splitlines())
    if not path.is_file() and not _NUMBERS.fullmatch(value):
        # Not numbers, so meant as a file name (--K0 calib/K.txt): say what is wrong with it.
        why = "is a directory" if path.is_dir() else "file not found"
        raise ImpError(f"{option}: {why}: {value} (give 'fx,fy,cx,cy', nine numbers, or a file with a 3x3 matrix)")
    try:
        return intrinsics_from_string(text)
    except ImpError as exc:
        where = f"file {value}" if path.is_file() else f"{value!r}"
        raise ImpError(f"{option}: {exc} (from {where}; give 'fx,fy,cx,cy' or a file with a 3x3 matrix)") from None


def focal_intrinsics(focal: float, size: tuple[int, int]) -> "np.ndarray":
    """K for a known focal length (pixels) and the principal point at the image centre."""
    import numpy as np

    from ..geometry.pose import intrinsics_from_array

    width, height = size
    # Pixel centres sit at integer coordinates, so the centre is (w - 1) / 2, as in default_intrinsics.
    return intrinsics_from_array(np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0],
                                           [0.0, 0.0, 1.0]]))
