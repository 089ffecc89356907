"""What the commands share: matcher options, intrinsics parsing, consoles, error handling.

Only click is imported at module level: `imp --version` and `imp --help` import every command
module, and must stay fast. numpy, torch and the library are imported inside functions.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, NoReturn, TypeVar

import click

from ..pipeline.options import CANDIDATES, GUIDES, MODES, MatcherOptions

if TYPE_CHECKING:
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
        from .. import ImpError

        try:
            return func(*args, **kwargs)
        except (ImpError, OSError) as exc:
            if os.environ.get(DEBUG_ENV):
                raise
            fail(_describe_os_error(exc) if isinstance(exc, OSError) else str(exc))
        except KeyboardInterrupt:
            fail("interrupted", EXIT_INTERRUPTED)

    return wrapper  # type: ignore[return-value]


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

FEATURES = ("rootsift", "superpoint")
DEVICES = ("auto", "cpu", "cuda")

_MATCHER_OPTIONS = [
    click.option("--features", type=click.Choice(FEATURES), default="rootsift", show_default=True,
                 help="Local features to extract."),
    click.option("--mode", type=click.Choice(MODES), default="imp", show_default=True,
                 help="imp: iterative matching and pose; eimp: adds adaptive pooling (faster)."),
    click.option("--max-keypoints", type=click.IntRange(min=1), default=2048, show_default=True,
                 help="Keypoints kept per image (strongest first)."),
    click.option("--resize", type=click.IntRange(min=0), default=1024, show_default=True,
                 help="Long image side used for extraction, in pixels; 0 keeps the original size."),
    click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True,
                 help="auto uses CUDA when available."),
    click.option("--threads", type=click.IntRange(min=1), default=None,
                 help="CPU threads for torch and OpenCV (default: their own choice)."),
    click.option("--weights", type=str, default=None, metavar="PATH",
                 help="Matcher weights file or folder (default: $IMPCLI_MATCHER_WEIGHTS, weights/, "
                      "~/.cache/impcli)."),
    click.option("--feature-weights", type=str, default=None, metavar="PATH",
                 help="Feature extractor weights (SuperPoint's superpoint_v1.pth)."),
    click.option("--num-blocks", type=click.IntRange(min=1), default=None,
                 help="Run at most this many network blocks (default: all)."),
    click.option("--match-threshold", type=click.FloatRange(0.0, 1.0), default=None,
                 help="Minimum match probability theta_m (default: the model's, 0.2)."),
    click.option("--ransac-threshold", type=click.FloatRange(min=0.0, min_open=True), default=1.0,
                 show_default=True,
                 help="Robust estimator threshold in pixels at 640 px, scaled with image size."),
    click.option("--no-early-stop", is_flag=True, help="Run every block even when the pose has converged."),
    click.option("--no-pose-guided", is_flag=True, help="Skip the final pose-guided matching."),
    click.option("--min-stop-inliers", type=click.IntRange(min=0), default=MatcherOptions.min_stop_inliers,
                 show_default=True,
                 help="Early stop only on a pose with at least this many inliers (0: the paper's test)."),
    click.option("--guide-with", type=click.Choice(GUIDES), default=MatcherOptions.guide_with, show_default=True,
                 help="Block estimate whose F gates pose-guided matching (last: the paper's)."),
    click.option("--min-pool-keypoints", type=click.IntRange(min=0), default=MatcherOptions.min_pool_keypoints,
                 show_default=True, help="EIMP: a set of at most this many keypoints is not pruned."),
    click.option("--pool-candidates", type=click.Choice(CANDIDATES), default=MatcherOptions.pool_candidates,
                 show_default=True,
                 help="EIMP: keypoints that stay by their best match's probability, or by matchability "
                      "(keeps more, slower)."),
]

#: The keyword arguments `matcher_options` adds to a command.
MATCHER_KEYS = (
    "features", "mode", "max_keypoints", "resize", "device", "threads", "weights", "feature_weights",
    "num_blocks", "match_threshold", "ransac_threshold", "no_early_stop", "no_pose_guided",
    "min_stop_inliers", "guide_with", "min_pool_keypoints", "pool_candidates",
)


def matcher_options(func: F) -> F:
    """Add every option of `Matcher` to a command (as keyword arguments named in MATCHER_KEYS)."""
    for option in reversed(_MATCHER_OPTIONS):
        func = option(func)
    return func


def pop_matcher_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Take the matcher options out of a command's keyword arguments."""
    return {key: kwargs.pop(key) for key in MATCHER_KEYS}


def build_matcher(options: dict[str, Any]) -> "Matcher":
    """A Matcher from the values of `matcher_options` (ImpError for bad weights or devices)."""
    from ..pipeline.matcher import Matcher

    threads = options["threads"]
    if threads:
        import cv2

        # Matcher sets torch's thread count; OpenCV (SIFT, RANSAC) has its own pool.
        cv2.setNumThreads(int(threads))
    return Matcher(
        features=options["features"],
        mode=options["mode"],
        max_keypoints=options["max_keypoints"],
        resize=options["resize"] or None,
        device=options["device"],
        weights=options["weights"] or None,
        threads=threads,
        feature_weights=options["feature_weights"] or None,
        num_blocks=options["num_blocks"],
        match_threshold=options["match_threshold"],
        ransac_threshold=options["ransac_threshold"],
        early_stop=not options["no_early_stop"],
        pose_guided=not options["no_pose_guided"],
        min_stop_inliers=options["min_stop_inliers"],
        guide_with=options["guide_with"],
        min_pool_keypoints=options["min_pool_keypoints"],
        pool_candidates=options["pool_candidates"],
    )


def check_output_path(path: str | None, option: str) -> None:
    """Fail before the work, not after it, when an output file cannot be created."""
    from .. import ImpError

    if not path:
        return
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if target.is_dir():
        raise ImpError(f"{option}: {path} is a directory; give a file name")
    if not folder.is_dir():
        raise ImpError(f"{option}: cannot write {path}: folder {folder} does not exist")


# --- intrinsics --------------------------------------------------------------------------------


def parse_intrinsics(value: str, option: str) -> "np.ndarray":
    """A 3x3 K from "fx,fy,cx,cy", nine numbers, or a text file holding a 3x3 matrix.

    A value naming an existing file is read as a file; anything else must be numbers.
    """
    from .. import ImpError
    from ..geometry.pose import intrinsics_from_string

    path = Path(value).expanduser()
    text = value
    if path.is_file():
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ImpError(f"{option}: cannot read {value}: {exc}") from None
        # numpy's text format allows '#' comments; keep only the numbers.
        text = " ".join(line.split("#", 1)[0] for line in text.splitlines())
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
