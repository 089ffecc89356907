"""`imp match`, `imp info` and the CLI's error handling, on two real 640x427 images."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import FAST_OPTIONS
from impcli.cli.main import cli
from impcli.io.results import write_json_atomic

# Herz-Jesu intrinsics from tests/data/pairs_with_gt.txt.
FX, FY, CX, CY = 574.8916667, 576.3165625, 316.8104167, 209.9159521
K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
# A random network rarely clears theta_m = 0.2; 0 keeps every mutual best match.
ALL_MUTUAL = ["--match-threshold", "0"]


def run(args: list[str], **kwargs) -> "object":
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False, **kwargs)


def assert_one_line_error(result) -> None:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, random_weights, herzjesu):
    """One match with K0 from a 3x3 file and K1 from 'fx,fy,cx,cy': (CLI result, JSON)."""
    folder = tmp_path_factory.mktemp("calibrated")
    k_file = folder / "K0.txt"
    np.savetxt(k_file, K)
    out = folder / "res.json"
    result = run(["match", *herzjesu, "--out", out, "--weights", random_weights, *FAST_OPTIONS, *ALL_MUTUAL,
                  "--K0", k_file, "--K1", f"{FX},{FY},{CX},{CY}"])
    assert result.exit_code == 0, result.output
    return result, json.loads(out.read_text())


def test_calibrated_json_holds_every_field_with_consistent_shapes(calibrated, herzjesu):
    _, data = calibrated
    assert data["images"][0] == {"path": str(herzjesu[0]), "width": 640, "height": 427}
    kp0, kp1 = np.array(data["keypoints0"]), np.array(data["keypoints1"])
    assert kp0.shape[1] == 2 and 0 < len(kp0) <= 256 and 0 < len(kp1) <= 256
    # Original pixels even though extraction ran at 320 px.
    assert kp0[:, 0].max() > 320 and kp0[:, 0].max() < 640
    matches = np.array(data["matches"])
    assert matches.ndim == 2 and matches.shape[1] == 2 and len(matches) == data["num_matches"] > 0
    assert matches[:, 0].max() < len(kp0) and matches[:, 1].max() < len(kp1)
    assert len(set(matches[:, 0])) == len(matches)  # one-to-one
    assert len(data["scores"]) == len(data["inliers"]) == len(matches)
    assert sum(data["inliers"]) == data["num_inliers"] > 0
    np.testing.assert_allclose(data["K0"], K)
    np.testing.assert_allclose(data["K1"], K)
    R, t = np.array(data["R"]), np.array(data["t"]).reshape(-1)
    assert np.array(data["F"]).shape == np.array(data["E"]).shape == (3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.norm(t) == pytest.approx(1.0, abs=1e-6)
    blocks = [it for it in data["iterations"] if "block" in it]
    assert [it["block"] for it in blocks] == list(range(1, len(blocks) + 1))
    assert all(it["keypoints0"] == len(kp0) for it in blocks)
    assert data["config"]["max_keypoints"] == 256 and data["config"]["match_threshold"] == 0.0
    assert data["timing"]["total_s"] >= data["timing"]["match_s"] > 0
    assert data["version"]


def test_summary_names_the_numbers_and_the_output(calibrated):
    result, data = calibrated
    out = result.stdout
    assert f"matches     {data['num_matches']}" in out
    assert f"inliers     {data['num_inliers']}" in out and "model E (calibrated)" in out
    assert "blocks run" in out and "pose" in out and "res.json" in out


def test_uncalibrated_json_on_stdout_has_null_pose_and_plot(tmp_path, random_weights, herzjesu):
    plot = tmp_path / "plot.png"
    result = run(["match", *herzjesu, "--json", "--viz", plot, "--weights", random_weights, *FAST_OPTIONS,
                  *ALL_MUTUAL, "--no-pose-guided", "--no-early-stop"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)  # nothing but the JSON on stdout
    assert data["E"] is None and data["R"] is None and data["t"] is None
    assert data["K0"] is None and data["K1"] is None
    assert data["F"] is not None and data["num_matches"] > 0
    assert not any(it.get("stage") == "pose_guided" for it in data["iterations"])
    assert data["config"]["pose_guided"] is False and data["config"]["early_stop"] is False
    assert plot.stat().st_size > 10_000


def test_the_papers_stop_test_and_gate_from_the_command_line(random_weights, herzjesu):
    result = run(["match", *herzjesu, "--json", "--weights", random_weights, *FAST_OPTIONS, *ALL_MUTUAL,
                  "--min-stop-inliers", "0", "--guide-with", "last", "--no-early-stop"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["config"]["min_stop_inliers"] == 0 and data["config"]["guide_with"] == "last"
    blocks = [it for it in data["iterations"] if "block" in it]
    guided = [it for it in data["iterations"] if it.get("stage") == "pose_guided"]
    # Gated with the last block's F, whatever its support.
    assert len(guided) == 1 and guided[0]["gated_by_block"] == blocks[-1]["block"]
    bad = run(["match", *herzjesu, "--weights", random_weights, "--guide-with", "first"])
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_eimp_pooling_options_from_the_command_line(random_weights, herzjesu):
    def blocks(*extra: str) -> tuple[dict, list[dict]]:
        result = run(["match", *herzjesu, "--json", "--weights", random_weights, *FAST_OPTIONS,
                      "--mode", "eimp", "--no-early-stop", *extra])
        assert result.exit_code == 0, result.output
        data = json.loads(result.stdout)
        return data["config"], [it for it in data["iterations"] if "block" in it]

    # 256 keypoints a view. Above the floor, pooling needs block 1's matches; at it, EIMP is IMP.
    config, pooled = blocks("--min-pool-keypoints", "64", "--pool-candidates", "matchability")
    assert config["min_pool_keypoints"] == 64 and config["pool_candidates"] == "matchability"
    assert "matches" in pooled[0]
    config, whole = blocks("--min-pool-keypoints", "256")
    assert config["pool_candidates"] == "best_match"
    assert "matches" not in whole[0] and all(b["keypoints0"] == 256 for b in whole)
    bad = run(["match", *herzjesu, "--weights", random_weights, "--pool-candidates", "attention"])
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_focal_sets_centred_intrinsics_for_both_images(tmp_path, weights_env, herzjesu):
    result = run(["match", *herzjesu, "--focal", "575", "--json", *FAST_OPTIONS, *ALL_MUTUAL])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    np.testing.assert_allclose(data["K0"], [[575, 0, 319.5], [0, 575, 213.0], [0, 0, 1]])
    assert data["R"] is not None and data["E"] is not None
    assert data["config"]["weights"] == str(weights_env)  # found through the environment variable


def test_tiny_image_gives_a_flagged_empty_result(tmp_path, random_weights, herzjesu):
    """An 8x8 image has no keypoints: exit 0, zero matches, flagged, geometry null."""
    from PIL import Image

    tiny = tmp_path / "tiny.png"
    Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(tiny)
    result = run(["match", tiny, herzjesu[1], "--json", "--weights", random_weights, *FAST_OPTIONS])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["num_matches"] == 0 and data["matches"] == [] and data["F"] is None
    assert "few_keypoints" in data["flags"]
    summary = run(["match", tiny, herzjesu[1], "--weights", random_weights, *FAST_OPTIONS])
    assert "few_keypoints" in summary.stdout and "matches     0" in summary.stdout


def _bad_inputs(tmp: Path, herzjesu: tuple[Path, Path], weights: Path) -> dict[str, tuple[list, str]]:
    corrupt = tmp / "corrupt.jpg"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    good, other = herzjesu
    w = ["--weights", weights]
    return {
        "missing file": ([tmp / "nope.jpg", other, *w], "not found"),
        "corrupt file": ([corrupt, other, *w], "corrupt"),
        "directory": ([tmp, other, *w], "directory"),
        "bad K string": ([good, other, "--K0", "575,abc,1,2", "--K1", "1,1,1,1", *w], "--K0"),
        "K with 3 numbers": ([good, other, "--K0", "1,2,3", "--K1", "1,1,1,1", *w], "4 numbers"),
        "only one K": ([good, other, "--K0", "1,1,1,1", *w], "both"),
        "focal and K": ([good, other, "--focal", "500", "--K0", "1,1,1,1", "--K1", "1,1,1,1", *w], "not both"),
        "missing weights": ([good, other, "--weights", tmp / "none.pt"], "none.pt"),
        "unwritable out": ([good, other, "--out", tmp / "no" / "dir" / "r.json", *w], "does not exist"),
    }


@pytest.mark.parametrize("case", ["missing file", "corrupt file", "directory", "bad K string", "K with 3 numbers",
                                  "only one K", "focal and K", "missing weights", "unwritable out"])
def test_bad_input_is_one_error_line_and_exit_1(case, tmp_path, random_weights, herzjesu):
    args, expected = _bad_inputs(tmp_path, herzjesu, random_weights)[case]
    result = run(["match", *args, *FAST_OPTIONS])
    assert_one_line_error(result)
    assert expected in result.stderr


def test_weights_from_a_missing_environment_path_is_one_error_line(tmp_path, monkeypatch, herzjesu):
    monkeypatch.setenv("IMPCLI_MATCHER_WEIGHTS", str(tmp_path / "gone.pt"))
    result = run(["match", *herzjesu, *FAST_OPTIONS])
    assert_one_line_error(result)
    assert "IMPCLI_MATCHER_WEIGHTS" in result.stderr


def test_version_and_help_do_not_import_torch():
    code = ("import sys; from click.testing import CliRunner; from impcli.cli.main import cli; "
            "r = CliRunner().invoke(cli, ['--version']); h = CliRunner().invoke(cli, ['--help']); "
            "print(r.output.strip()); assert 'imp match' in h.output; "
            "assert not {'torch', 'cv2', 'numpy'} & set(sys.modules), sorted({'torch', 'cv2', 'numpy'} & set(sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith("imp (impcli) ")


def test_python_dash_m_impcli_is_the_imp_command():
    # For checkouts run with PYTHONPATH=src (a device machine, say), where no `imp` script exists.
    done = subprocess.run([sys.executable, "-m", "impcli", "match", "--help"], capture_output=True, text=True,
                          timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("Usage: imp match")
    bad = subprocess.run([sys.executable, "-m", "impcli", "nonsense"], capture_output=True, text=True, timeout=60,
                         check=False)
    assert bad.returncode == 2 and "No such command" in bad.stderr


def test_the_imp_script_writes_everything_and_ends_with_objects_frozen(tmp_path, weights_env, herzjesu):
    """`main` (the `imp` script) has the process end without the collector's final passes over
    torch's objects: they are frozen by then. The result file is whole and the status 0."""
    out = tmp_path / "res.json"
    code = ("import atexit, gc, sys; "
            # Registered before main's own handler, so it runs after it (handlers run last-in first-out).
            "atexit.register(lambda: print('frozen at exit:', gc.get_freeze_count(), flush=True)); "
            "from impcli.cli.main import main; sys.argv = ['imp', *sys.argv[1:]]; main()")
    done = subprocess.run([sys.executable, "-c", code, "match", *map(str, herzjesu), "--out", str(out), "--quiet",
                           *FAST_OPTIONS], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    frozen = int(done.stdout.rsplit("frozen at exit:", 1)[1])
    assert frozen > 10_000  # torch's objects, at least
    data = json.loads(out.read_text())
    assert data["num_matches"] == len(data["matches"]) > 0


def test_info_reports_versions_and_weights(weights_env, monkeypatch, tmp_path):
    monkeypatch.setenv("IMPCLI_SUPERPOINT_WEIGHTS", str(tmp_path / "absent.pth"))
    result = run(["info", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["versions"]) >= {"impcli", "torch", "opencv", "numpy"}
    assert report["weights"]["matcher (rootsift)"] == str(weights_env)
    assert report["weights"]["superpoint"] == "not found"
    assert report["threads"]["torch"] >= 1 and isinstance(report["cuda"]["available"], bool)
    text = run(["info"]).stdout
    assert "torch" in text and "not found" in text


def test_json_writer_is_atomic_and_strict(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("old")
    write_json_atomic(target, {"a": np.float32(1.5), "b": float("nan"), "c": np.arange(3)})
    assert json.loads(target.read_text()) == {"a": 1.5, "b": None, "c": [0, 1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left

