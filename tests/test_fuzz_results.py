"""Fuzzing `imp viz`'s reader of result JSON: a valid result with keys dropped, values replaced
by any JSON value, numbers made huge or NaN, the file cut short.

A result `read_result` accepts must also plot (the figure is drawn, every option on): the
check belongs to the reader, not to the plot half-way through.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from click.testing import CliRunner
from hypothesis import example, given
from hypothesis import strategies as st
from PIL import Image

from fuzzing import budget, result_or_imp_error
from impcli.cli.main import cli
from impcli.cli.viz import figure, read_result
from impcli.pipeline.result import MatchResult
from impcli.pipeline.trace import BlockEntry, PoseGuidedEntry

SIZES = ((40, 30), (36, 28))

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False, allow_subnormal=False) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)
#: Numbers JSON can spell that Python's json reads as inf, NaN or huge integers.
WILD_NUMBERS = ["1e400", "-1e400", "NaN", "Infinity", "123456789012345678901234567890", "-0", "1.5"]


def valid_result(folder: Path) -> dict:
    """A small, self-consistent result, with its two images written to `folder`."""
    rng = np.random.default_rng(1)
    paths = []
    for i, (w, h) in enumerate(SIZES):
        path = folder / f"im{i}.png"
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
        paths.append(str(path))
    k0 = rng.uniform(0, 28, (6, 2)).astype(np.float32)
    k1 = rng.uniform(0, 28, (5, 2)).astype(np.float32)
    result = MatchResult(
        keypoints0=k0, keypoints1=k1, matches=np.array([[0, 1], [2, 3], [5, 4]]), scores=np.array([0.9, 0.5, 0.2]),
        inliers=np.array([True, False, True]), image_size0=SIZES[0], image_size1=SIZES[1],
        F=np.array([[0, -1e-3, 0.1], [1e-3, 0, -0.2], [-0.1, 0.2, 1.0]]), R=np.eye(3), t=np.array([1.0, 0, 0]),
        iterations=[BlockEntry(1, 6, 5, matches=3, inliers=2), PoseGuidedEntry(1, 3)],
        flags=["few_keypoints"], reasons={"few_keypoints": "six"}, timing={"total": 0.1},
        config={"mode": "imp"}, paths=(paths[0], paths[1]),
    )
    return result.to_dict()


@st.composite
def mutations(draw) -> list[tuple[list, object]]:
    """Edits to apply: (path of keys / indices into the result, new value or DELETE)."""
    keys = ["images", "keypoints0", "keypoints1", "matches", "scores", "inliers", "F", "E", "R", "t",
            "iterations", "flags", "reasons", "timing", "config", "num_matches"]
    edits = []
    for _ in range(draw(st.integers(1, 3))):
        path = [draw(st.sampled_from(keys))]
        path += draw(st.lists(st.one_of(st.integers(0, 6), st.sampled_from(["width", "height", "path", "block",
                                                                             "matches", "mode", "stage"])),
                              max_size=2))
        value = draw(st.one_of(st.just("DELETE"), JSON, st.sampled_from(WILD_NUMBERS).map(lambda s: ("RAW", s))))
        edits.append((path, value))
    return edits


def apply(data: dict, edits: list) -> str:
    """The JSON text of `data` with the edits made (RAW values are spliced in as written)."""
    raws = []
    for path, value in edits:
        node = data
        for step in path[:-1]:
            try:
                node = node[step]
            except (KeyError, IndexError, TypeError):
                break
        else:
            last = path[-1]
            if isinstance(value, tuple):
                raws.append(value[1])
                value = f"@RAW{len(raws) - 1}@"
            try:
                if value == "DELETE":
                    del node[last]
                else:
                    node[last] = value
            except (KeyError, IndexError, TypeError):
                pass
    text = json.dumps(data)
    for i, raw in enumerate(raws):
        text = text.replace(f'"@RAW{i}@"', raw)
    return text


@budget(ci=80, long=5_000)
@given(edits=mutations(), cut=st.one_of(st.none(), st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)))
@example(edits=[(["matches", 0, 0], ("RAW", "123456789012345678901234567890"))], cut=None)
@example(edits=[(["images", 0, "width"], ("RAW", "1e400"))], cut=None)
@example(edits=[(["config"], [1, 2])], cut=None)
@example(edits=[(["iterations"], [1, "x", None])], cut=None)
@example(edits=[(["iterations", 0, "matches"], "many")], cut=None)
@example(edits=[(["flags"], {"a": 1})], cut=None)
@example(edits=[(["images", 0, "path"], 7)], cut=None)
def test_result_files_are_refused_or_plotted(tmp_path_factory, edits, cut):
    folder = tmp_path_factory.mktemp("viz")
    text = apply(valid_result(folder), edits)
    if cut is not None:
        text = text[: int(len(text) * cut)]
    path = folder / "res.json"
    path.write_text(text, encoding="utf-8")
    result, error = result_or_imp_error(lambda: read_result(path))
    if error is not None:
        return
    plot, error = result_or_imp_error(lambda: figure(result, json_path=path, iterations=True,
                                                     epipolar=2 if result.F is not None else 0))
    if error is None:
        assert plot.ndim == 3 and plot.shape[2] == 3


def test_the_unedited_result_plots(tmp_path):
    path = tmp_path / "res.json"
    path.write_text(json.dumps(valid_result(tmp_path)))
    assert figure(read_result(path), json_path=path, iterations=True, epipolar=2).shape[2] == 3


@budget(ci=6, long=500)
@given(edits=mutations())
def test_imp_viz_fails_with_one_line_and_exit_status_1(tmp_path_factory, edits):
    """The command itself: exit 0 with a PNG, or exit 1 and one line on stderr."""
    folder = tmp_path_factory.mktemp("vizcli")
    path = folder / "res.json"
    path.write_text(apply(valid_result(folder), edits))
    out = folder / "plot.png"
    run = CliRunner().invoke(cli, ["viz", str(path), "--out", str(out), "--iterations", "-q"])
    assert run.exception is None or isinstance(run.exception, SystemExit), run.exception
    if run.exit_code == 0:
        assert out.is_file() and out.stat().st_size > 0
    else:
        assert run.exit_code == 1 and len(run.output.strip().splitlines()) == 1, run.output
        assert not out.exists()
