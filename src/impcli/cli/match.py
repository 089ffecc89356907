"""`imp match A B`: one image pair, a JSON result and a short summary."""

from __future__ import annotations

import os
import sys
import time
from typing import TYPE_CHECKING, Any

import click

from ..io.text import user_path
from .common import (
    build_matcher,
    check_output_path,
    focal_intrinsics,
    matcher_options,
    parse_intrinsics,
    pop_matcher_options,
    spinner,
    stdout_console,
    user_errors,
)

if TYPE_CHECKING:
    import numpy as np

    from ..pipeline.result import MatchResult

EXAMPLES = """
\b
Examples:
  imp match a.jpg b.jpg                         summary on the terminal
  imp match a.jpg b.jpg --out res.json          full result as JSON
  imp match a.jpg b.jpg --K0 K.txt --K1 K.txt   with intrinsics: E, R, t too
  imp match a.jpg b.jpg --focal 1200 --viz plot.png
  imp match a.jpg b.jpg --json | jq .num_inliers

\b
Intrinsics (--K0/--K1) are 'fx,fy,cx,cy', nine numbers, or a text file with a 3x3
matrix, in pixels of the original images. Without them only F is estimated and
E, R, t are null. Every coordinate in the output is in original image pixels.
An image too small or too plain for keypoints gives zero matches, flagged
(e.g. few_keypoints), and exit status 0. Degenerate geometry (the same image
twice, a pure rotation, a rank-1 F) is flagged degenerate:<case> with the reason,
and F (and the pose where undetermined) is null.
"""


def _intrinsics(k0: str | None, k1: str | None, focal: float | None) -> tuple[Any, Any]:
    from ..errors import ImpError

    if focal is not None and (k0 or k1):
        raise ImpError("give either --focal or --K0/--K1, not both")
    if bool(k0) != bool(k1):
        raise ImpError("give intrinsics for both images (--K0 and --K1) or for neither")
    if k0 and k1:
        return parse_intrinsics(k0, "--K0"), parse_intrinsics(k1, "--K1")
    return None, None


def _same_file(a: str, b: str) -> bool:
    """Do two paths name one file (the same resolved path, or a hard / symbolic link to it)?"""
    if user_path(a).resolve() == user_path(b).resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet): not the same file
        return False


def refuse_overwriting_inputs(outputs: dict[str, str | None], inputs: tuple[str, str]) -> None:
    """ImpError when an output path names an input image (or another output)."""
    from ..errors import ImpError

    named = [(option, path) for option, path in outputs.items() if path]
    for option, path in named:
        for label, image in zip(("A", "B"), inputs):
            if _same_file(path, image):
                raise ImpError(f"{option} {path} is input image {label}; refusing to overwrite it")
    for i, (option, path) in enumerate(named):
        for other, other_path in named[i + 1:]:
            if _same_file(path, other_path):
                raise ImpError(f"{option} and {other} name the same file {path}; give two files")


def run_match(matcher: Any, image0: str, image1: str, K0: Any, K1: Any, focal: float | None,
              status: Any) -> tuple["MatchResult", Any, Any]:
    """Extract, build K from --focal when asked (it needs the image sizes), and match."""
    start = time.perf_counter()
    status.update("Extracting features of both images")
    feats0, feats1 = matcher.extract_pair(image0, image1)
    extract_s = time.perf_counter() - start
    if focal is not None:
        K0, K1 = focal_intrinsics(focal, feats0.image_size), focal_intrinsics(focal, feats1.image_size)
    status.update(f"Matching {len(feats0)} and {len(feats1)} keypoints")
    result = matcher.match_features(feats0, feats1, K0, K1)
    result.timing["extract_s"] = extract_s
    result.timing["total_s"] = extract_s + result.timing["match_s"]
    result.paths = (image0, image1)
    return result, K0, K1


def result_dict(result: "MatchResult", K0: Any, K1: Any) -> dict[str, Any]:
    """MatchResult.to_dict plus the intrinsics used (null when none)."""
    data = result.to_dict()
    data["K0"] = None if K0 is None else K0.tolist()
    data["K1"] = None if K1 is None else K1.tolist()
    return data


def _rotation_deg(R: "np.ndarray") -> float:
    import numpy as np

    from ..geometry.pose import angle_error_rotation

    return angle_error_rotation(R, np.eye(3))


def summary_rows(result: "MatchResult") -> list[tuple[str, str]]:
    """The human summary of a result, as (label, value) rows."""
    total_blocks = result.config.get("model", {}).get("num_blocks")
    n0, n1 = len(result.keypoints0), len(result.keypoints1)
    ratio = f" ({100.0 * result.num_inliers / result.num_matches:.0f}%)" if result.num_matches else ""
    model = "E (calibrated)" if result.E is not None else ("F" if result.F is not None else "none")
    ran = f"{result.blocks_run}" + (f" of {total_blocks}" if total_blocks else "")
    if total_blocks and result.blocks_run < total_blocks:
        ran += " (early stop)"
    if result.pose_guided:
        ran += " + pose-guided"
    rows = [
        ("keypoints", f"{n0} / {n1}"),
        ("matches", f"{result.num_matches}"),
        ("inliers", f"{result.num_inliers}{ratio}, model {model}"),
        ("blocks run", ran),
    ]
    if result.R is not None and result.t is not None:
        t = ", ".join(f"{v:+.3f}" for v in result.t.reshape(-1))
        rows.append(("pose", f"rotation {_rotation_deg(result.R):.2f} deg, t direction ({t})"))
    timing = result.timing
    rows.append(("time", f"{timing.get('total_s', 0.0):.2f} s (extract {timing.get('extract_s', 0.0):.2f} s, "
                         f"match {timing.get('match_s', 0.0):.2f} s)"))
    rows.append(("flags", ", ".join(result.flags) if result.flags else "none"))
    rows += [("why", f"{flag}: {reason}") for flag, reason in result.reasons.items()]
    return rows


def print_summary(result: "MatchResult", console: Any) -> None:
    def image_label(i: int) -> str:
        path = result.paths[i] or f"image {i}"
        w, h = result.image_size0 if i == 0 else result.image_size1
        return f"{path} ({w}x{h})"

    console.print(f"{image_label(0)}  vs  {image_label(1)}")
    for label, value in summary_rows(result):
        console.print(f"  {label:<11} {value}")


@click.command(epilog=EXAMPLES, short_help="Match two images: matches, F, and E/R/t with intrinsics.")
@click.argument("image0", metavar="A")
@click.argument("image1", metavar="B")
@click.option("--out", "-o", type=click.Path(dir_okay=False), default=None,
              help="Write the result as JSON here (atomically).")
@click.option("--json", "as_json", is_flag=True, help="Print the JSON result to stdout instead of a summary.")
@click.option("--K0", "--k0", "k0", default=None, metavar="K", help="Intrinsics of A: 'fx,fy,cx,cy' or a 3x3 file.")
@click.option("--K1", "--k1", "k1", default=None, metavar="K", help="Intrinsics of B: 'fx,fy,cx,cy' or a 3x3 file.")
@click.option("--focal", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Focal length in pixels for both images, principal point at the centre.")
@click.option("--viz", type=click.Path(dir_okay=False), default=None, help="Also save a match plot (PNG).")
@matcher_options
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors (and --json output).")
@user_errors
def match(image0: str, image1: str, out: str | None, as_json: bool, k0: str | None, k1: str | None,
          focal: float | None, viz: str | None, quiet: bool, **kwargs: Any) -> None:
    """Match two images and estimate their two-view geometry (F; E, R, t with intrinsics).

    Prints a summary, or writes the full result (keypoints, matches, scores, inlier mask,
    F, E, R, t and the per-block trace) as JSON with --out / --json.
    """
    options = pop_matcher_options(kwargs)
    K0, K1 = _intrinsics(k0, k1, focal)
    check_output_path(out, "--out")
    check_output_path(viz, "--viz")
    refuse_overwriting_inputs({"--out": out, "--viz": viz}, (image0, image1))
    with spinner("Loading the matcher", quiet) as status:
        matcher = build_matcher(options)
        result, K0, K1 = run_match(matcher, image0, image1, K0, K1, focal, status)

    data = result_dict(result, K0, K1)
    if out:
        from ..io.results import write_json_atomic

        write_json_atomic(out, data)
    if viz:
        from .viz import render

        render(result, viz)
    if as_json:
        from ..io.results import to_json

        click.echo(to_json(data))
    elif not quiet:
        console = stdout_console()
        print_summary(result, console)
        for label, path in (("result", out), ("plot", viz)):
            if path:
                console.print(f"  {label:<11} {path}")
    sys.stdout.flush()
