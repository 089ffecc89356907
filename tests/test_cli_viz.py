"""`imp viz` and the drawing functions behind it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from conftest import DATA, FAST_OPTIONS
from impcli.cli.main import cli
from impcli.visualization import plot

K = "574.8916667,576.3165625,316.8104167,209.9159521"


def run(args: list):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def colour_pixels(image: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> int:
    return int(np.all(np.abs(image.astype(int) - colour) < tol, axis=2).sum())


@pytest.fixture(scope="module")
def results(tmp_path_factory, random_weights, herzjesu):
    """A calibrated result JSON and an uncalibrated one, from real matches."""
    folder = tmp_path_factory.mktemp("viz")
    paths = {}
    for name, extra in (("calibrated", ["--K0", K, "--K1", K]), ("plain", [])):
        paths[name] = folder / f"{name}.json"
        result = run(["match", *herzjesu, "--out", paths[name], "--weights", random_weights, *FAST_OPTIONS,
                      "--match-threshold", "0", "--quiet", *extra])
        assert result.exit_code == 0, result.output
    return paths


def test_plot_shows_both_images_with_green_inliers_and_red_outliers(results, tmp_path, herzjesu):
    out = tmp_path / "plot.png"
    result = run(["viz", results["plain"], "--out", out])
    assert result.exit_code == 0, result.output
    image = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert image.shape[1] == 640 + plot.GAP + 640
    header_height = image.shape[0] - 427 - 2
    assert 30 < header_height < 80
    # Both images at 1:1 (427 px high), side by side below the header.
    body = image[-427:]
    original = np.concatenate([np.asarray(Image.open(p).convert("RGB")).astype(int) for p in herzjesu], axis=1)
    shown = np.concatenate([body[:, :640], body[:, 640 + plot.GAP:]], axis=1)
    assert (np.abs(shown - original).max(axis=2) < 3).mean() > 0.5
    # Lines pull pixels towards green (inliers) and towards red (outliers).
    r, g, b = (shown - original).transpose(2, 0, 1)
    data = json.loads(results["plain"].read_text())
    assert 0 < data["num_inliers"] < data["num_matches"]
    assert np.count_nonzero((g - r > 60) & (g - b > 30)) > 1000
    assert np.count_nonzero((r - g > 60) & (r - b > 30)) > 200


def test_iteration_strip_and_epipolar_lines_add_to_the_plot(results, tmp_path):
    plain, extended = tmp_path / "a.png", tmp_path / "b.png"
    assert run(["viz", results["calibrated"], "--out", plain]).exit_code == 0
    result = run(["viz", results["calibrated"], "--out", extended, "--iterations", "--epipolar", "8",
                  "--gt", DATA / "pairs_with_gt.txt"])
    assert result.exit_code == 0, result.output
    a, b = np.asarray(Image.open(plain)), np.asarray(Image.open(extended))
    assert b.shape[0] == a.shape[0] + 2 + 190 and b.shape[1] == a.shape[1]
    strip = b[-190:]
    assert colour_pixels(strip, plot.KEYPOINTS0, 10) > 200 and colour_pixels(strip, plot.INLIER, 10) > 50


def test_default_output_is_beside_the_json(results):
    result = run(["viz", results["plain"], "--quiet"])
    assert result.exit_code == 0 and result.stdout == ""
    assert results["plain"].with_suffix(".png").is_file()


def test_images_folder_overrides_stored_paths(results, tmp_path, herzjesu):
    data = json.loads(results["plain"].read_text())
    for image in data["images"]:
        image["path"] = f"/nowhere/{image['path'].rsplit('/', 1)[-1]}"
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(data))
    missing = run(["viz", moved, "--out", tmp_path / "x.png"])
    assert missing.exit_code == 1 and "--images" in missing.stderr and "Traceback" not in missing.output
    folder = tmp_path / "imgs"
    folder.mkdir()
    for path in herzjesu:
        shutil.copy(path, folder)
    assert run(["viz", moved, "--images", folder, "--out", tmp_path / "x.png"]).exit_code == 0


@pytest.mark.parametrize("case", ["not json", "wrong image", "gt without pose", "missing file", "bad trace"])
def test_viz_errors_are_one_line(case, results, tmp_path):
    target = results["plain"]
    extra: list = []
    if case == "not json":
        target = tmp_path / "bad.json"
        target.write_text("{not json")
    elif case == "wrong image":
        data = json.loads(results["plain"].read_text())
        small = tmp_path / "small.png"
        Image.new("RGB", (100, 80)).save(small)
        data["images"][0]["path"] = str(small)
        target = tmp_path / "wrong.json"
        target.write_text(json.dumps(data))
    elif case == "gt without pose":
        extra = ["--gt", DATA / "pairs_with_gt.txt"]
    elif case == "bad trace":
        data = json.loads(results["plain"].read_text())
        data["iterations"].append({"stage": "refinement", "matches": 3})  # no entry writes this
        target = tmp_path / "trace.json"
        target.write_text(json.dumps(data))
    else:
        target = tmp_path / "absent.json"
    result = run(["viz", target, "--out", tmp_path / "p.png", *extra])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("Error: ")


def test_epipolar_line_passes_through_its_match():
    """Pure sideways motion: F = [t]x with t = x axis, so the epipolar lines are the rows."""
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    image = np.zeros((100, 120, 3), np.uint8)
    canvas, layout = plot.side_by_side(image, image)
    kp0, kp1 = np.array([[30.0, 40.0]]), np.array([[70.0, 40.0]])
    drawn = plot.draw_epipolar_lines(canvas, layout, ((120, 100), (120, 100)), F, kp0, kp1,
                                     np.array([[0, 0]]), np.array([True]), 1)
    changed = np.any(drawn != canvas, axis=2)
    rows = np.flatnonzero(changed[:, 45:115].any(axis=1))  # image 0, right of the dot at x = 30
    assert set(rows) <= set(range(37, 44)) and 40 in rows
    assert changed[40, 5:115].all()  # the line spans image 0 along row 40 ...
    assert changed[40, layout.offset1 + 5 : layout.offset1 + 115].all()  # ... and image 1
    assert not changed[:30, :].any() and not changed[50:, :].any()


def test_iteration_strip_has_one_group_per_block():
    trace = [{"block": b, "keypoints0": 100, "keypoints1": 90, "matches": 40, "inliers": 30} for b in (1, 2)]
    strip = plot.iteration_strip(trace, 400, final=(45, 35))
    assert strip.shape == (190, 400, 3)
    bars = np.all(strip == plot.INLIER, axis=2)
    columns = np.flatnonzero(bars.any(axis=0))
    groups = 1 + np.count_nonzero(np.diff(columns) > 1)  # legend swatch + 2 blocks + final
    assert groups == 4


def test_result_without_matches_or_keypoints_still_plots(results, tmp_path):
    data = json.loads(results["plain"].read_text())
    data.update(keypoints0=[], matches=[], scores=[], inliers=[], num_matches=0, num_inliers=0, F=None)
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(data))
    result = run(["viz", empty, "--out", tmp_path / "empty.png", "--iterations"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "empty.png").stat().st_size > 10_000
    no_f = run(["viz", empty, "--out", tmp_path / "e.png", "--epipolar", "4"])
    assert no_f.exit_code == 1 and "needs F" in no_f.stderr
