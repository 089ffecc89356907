"""`imp viz RES.json`: a match plot, optionally with the per-block strip and epipolar lines."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from .common import check_output_path, stdout_console, user_errors

if TYPE_CHECKING:
    import numpy as np

    from ..pipeline.result import MatchResult

EXAMPLES = """
\b
Examples:
  imp viz res.json                              writes res.png beside res.json
  imp viz res.json --out plot.png --iterations  adds the per-block strip
  imp viz res.json --epipolar 12                12 epipolar lines from F
  imp viz res.json --gt pairs_with_gt.txt       pose errors in the header
  imp viz res.json --images /data/scene         images looked up in that folder
  imp viz out/model --out top.png               a reconstruction's cameras and points from above

\b
Inliers are green, outliers red. --gt takes a pairs_with_gt file (the line of
this pair is found by image names) or a file with the 4x4 T_0to1.
"""


def _find_image(path: str | None, index: int, json_path: Path | None, images: str | None) -> Path:
    """Where image `index` of a result is: --images DIR first, then as stored, then beside the JSON."""
    from ..errors import ImpError

    if not path:
        raise ImpError(f"the result does not say where image {index} is; pass --images DIR")
    stored = Path(path)
    candidates = []
    if images:
        candidates += [Path(images) / stored.name] + ([Path(images) / stored] if not stored.is_absolute() else [])
    candidates.append(stored)
    if json_path is not None and not stored.is_absolute():
        candidates.append(json_path.parent / stored)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ImpError(f"image {index} not found: {path}" + ("" if images else " (pass --images DIR)"))


def _load_display_image(path: Path, size: tuple[int, int]) -> "np.ndarray":
    from ..errors import ImpError
    from ..visualization.plot import load_rgb

    try:
        image = load_rgb(path)
    except Exception as exc:  # noqa: BLE001 - Pillow raises many types for unreadable files
        raise ImpError(f"cannot read image {path}: {exc}") from None
    if (image.shape[1], image.shape[0]) != tuple(size):
        raise ImpError(
            f"{path} is {image.shape[1]}x{image.shape[0]} but the result was computed on a "
            f"{size[0]}x{size[1]} image; is it the right file?"
        )
    return image


def ground_truth_pose(source: str, names: tuple[str | None, str | None]) -> "np.ndarray":
    """T_0to1 from a pairs_with_gt file (line of these image names) or a file of 16 numbers."""
    import numpy as np

    from ..errors import ImpError
    from ..io.pairs import read_pairs, rigid_transform
    from ..io.text import read_text

    path = Path(source)
    try:
        numbers = read_text(path, "file").replace(",", " ").split()
    except ImpError as exc:
        raise ImpError(f"--gt: {exc}") from None
    if len(numbers) == 16:
        try:
            values = np.array([float(v) for v in numbers])
        except ValueError:
            raise ImpError(f"--gt: {source} holds 16 values but not all are numbers") from None
        return rigid_transform(values, f"--gt: {source}")
    wanted = tuple(os.path.basename(n or "") for n in names)
    for entry in read_pairs(path):
        if entry.T_0to1 is not None and (os.path.basename(entry.name0), os.path.basename(entry.name1)) == wanted:
            return entry.T_0to1
    raise ImpError(f"--gt: no line for {wanted[0]} {wanted[1]} with a T_0to1 in {source}")


def titles(result: "MatchResult", pose_errors: tuple[float, float] | None = None) -> tuple[str, str]:
    """The header lines: counts first, then where the numbers come from."""
    mode = str(result.config.get("mode", "imp")).upper()
    ratio = f" ({100.0 * result.num_inliers / result.num_matches:.0f}%)" if result.num_matches else ""
    title = f"{mode}   {result.num_matches} matches   {result.num_inliers} inliers{ratio}   {result.blocks_run} blocks"
    if pose_errors is not None:
        title += f"   pose error R {pose_errors[0]:.2f}°  t {pose_errors[1]:.2f}°"
    names = [os.path.basename(p) if p else f"image {i}" for i, p in enumerate(result.paths)]
    sizes = [f"{w}x{h}" for w, h in (result.image_size0, result.image_size1)]
    subtitle = f"{names[0]} ({sizes[0]})  |  {names[1]} ({sizes[1]})"
    subtitle += f"   keypoints {len(result.keypoints0)} / {len(result.keypoints1)}"
    if result.flags:
        subtitle += "   flags: " + ", ".join(result.flags)
    return title, subtitle


def figure(result: "MatchResult", json_path: Path | None = None, images: str | None = None,
           gt: str | None = None, iterations: bool = False, epipolar: int = 0) -> "np.ndarray":
    """The plot of a result as an RGB array (the images are read from disk)."""
    from ..errors import ImpError
    from ..geometry.pose import relative_pose_error
    from ..visualization.plot import match_figure

    shown = [
        _load_display_image(_find_image(result.paths[i], i, json_path, images), size)
        for i, size in enumerate((result.image_size0, result.image_size1))
    ]
    errors = None
    if gt:
        T = ground_truth_pose(gt, result.paths)
        if result.R is None or result.t is None:
            raise ImpError("--gt needs a pose in the result: match with intrinsics (--K0/--K1 or --focal)")
        errors = relative_pose_error(T, result.R, result.t)
    if epipolar and result.F is None:
        raise ImpError("--epipolar needs F, and this result has none")
    title, subtitle = titles(result, errors)
    return match_figure(
        shown[0], shown[1], result.keypoints0, result.keypoints1, result.matches, result.inliers,
        title=title, subtitle=subtitle, F=result.F, epipolar=epipolar,
        iterations=[entry.to_dict() for entry in result.iterations] if iterations else None,
    )


def render(result: "MatchResult", out: str | os.PathLike[str], **options: Any) -> None:
    """Draw a result and save it as PNG."""
    from ..visualization.plot import save_png

    save_png(figure(result, **options), out)


def read_result(path: Path) -> "MatchResult":
    """A MatchResult from a JSON file written by `imp match` or `imp batch --json-dir`."""
    from ..errors import ImpError
    from ..io.text import read_text
    from ..pipeline.result import MatchResult, check_result

    text = read_text(path, "result file")
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ImpError(f"{path} is not JSON ({exc})".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise ImpError(f"{path} is not an impcli result JSON (it holds a {type(data).__name__}, not an object)")
    try:
        result = _from_dict(MatchResult, data)
    except KeyError as exc:
        raise ImpError(f"{path} is not an impcli result JSON (missing key {exc})") from None
    except (ValueError, TypeError, IndexError, AttributeError, OverflowError) as exc:
        raise ImpError(f"{path} is not an impcli result JSON ({exc})".splitlines()[0]) from None
    try:
        check_result(result)
    except ImpError as exc:
        raise ImpError(f"{path}: {exc}") from None
    return result


# Array fields of a result and the width of one row (0: one value per row).
_ARRAYS = {"keypoints0": 2, "keypoints1": 2, "matches": 2, "scores": 0, "inliers": 0}


def _from_dict(cls: Any, data: dict[str, Any]) -> "MatchResult":
    """MatchResult.from_dict, also for results with no keypoints or no matches.

    from_dict builds an empty array as np.zeros((-1, 2)), which raises; so empty arrays get
    one placeholder row for the call, and are emptied again after it.
    """
    empty = [key for key in _ARRAYS if not data.get(key)]
    padded = dict(data, **{key: [[0, 0]] if _ARRAYS[key] else [0] for key in empty})
    result = cls.from_dict(padded)
    for key in empty:
        setattr(result, key, getattr(result, key)[:0])
    return result


def _top_view(model: Path, target: Path, quiet: bool) -> None:
    """A model's cameras and points from above (reconstruction.topview)."""
    from ..errors import ImpError
    from ..reconstruction.mapping import is_model_folder
    from ..reconstruction.topview import write_top_view

    if not is_model_folder(model):
        raise ImpError(f"{model} is a folder but holds no COLMAP model (images.bin or images.txt)")
    check_output_path(str(target), "--out")
    write_top_view(model, target)
    if not quiet:
        stdout_console().print(f"Wrote {target}")


@click.command(epilog=EXAMPLES, short_help="Plot a result (inliers, per-block trace) or a model (top view).")
@click.argument("result_path", metavar="RES.json|MODEL")
@click.option("--out", "-o", type=click.Path(dir_okay=False), default=None,
              help="PNG to write (default: RES.png beside RES.json).")
@click.option("--images", type=str, default=None, metavar="DIR", help="Folder to find the images in (overrides the stored paths).")
@click.option("--iterations", is_flag=True, help="Add a strip with keypoints, matches and inliers per block.")
@click.option("--epipolar", type=click.IntRange(min=0), default=0, metavar="N",
              help="Draw N epipolar lines from F.")
@click.option("--gt", type=str, default=None, metavar="FILE", help="Ground truth: a pairs_with_gt file or a 4x4 T_0to1 file.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
@user_errors
def viz(result_path: str, out: str | None, images: str | None, iterations: bool, epipolar: int,
        gt: str | None, quiet: bool) -> None:
    """Plot a match result: the two images side by side, inliers green, outliers red.

    Given a COLMAP model folder instead (imp reconstruct's OUT/model), draw the cameras and
    points from above.
    """
    path = Path(result_path)
    if path.is_dir():
        _top_view(path, Path(out) if out else path.with_name(f"{path.name}_topview.png"), quiet)
        return
    result = read_result(path)
    target = Path(out) if out else path.with_suffix(".png")
    check_output_path(str(target), "--out")
    if target.resolve() == path.resolve() or (target.exists() and os.path.samefile(target, path)):
        from ..errors import ImpError

        raise ImpError(f"--out {target} is the result file itself; refusing to overwrite it")
    render(result, target, json_path=path, images=images, gt=gt, iterations=iterations, epipolar=epipolar)
    if not quiet:
        stdout_console().print(f"Wrote {target}")
