"""Evaluation: pairs files, the descriptor baselines, metrics end to end, the `eval` command."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import click
import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from rich.console import Console

from impcli import ImpError
from impcli.cli.eval import eval_command
from impcli.evaluation.evaluate import evaluate
from impcli.evaluation.methods import build_methods, parse_method, parse_methods
from impcli.evaluation.pairs import HomographyPair, PosePair, read_pairs
from impcli.evaluation.report import report_to_dict, set_table, write_json
from impcli.geometry.metrics import pose_auc
from impcli.models.imp import IMP, IMPConfig, load_model, save_model
from impcli.models.nearest_neighbor import mutual_nn, nearest_neighbours, nn_ratio

DATA = Path(__file__).parent / "data"
FAST = dict(max_keypoints=256, resize=320)

# A mild homography for a 640 x 427 image: rotation, scale, shift and a little perspective.
H_TEST = np.array([[0.92, -0.08, 40.0], [0.06, 0.95, 15.0], [5e-5, -3e-5, 1.0]])


def _numbers(a: np.ndarray) -> str:
    return " ".join(f"{v:.10g}" for v in np.asarray(a).ravel())


def _pose_line(name0: str, name1: str, K0: np.ndarray, K1: np.ndarray, T: np.ndarray) -> str:
    return f"{name0} {name1} 0 0 {_numbers(K0)} {_numbers(K1)} {_numbers(T)}"


def _gt_pair() -> PosePair:
    pair = read_pairs(DATA / "pairs_with_gt.txt").pairs[0]
    assert isinstance(pair, PosePair)
    return pair


# --------------------------------------------------------------------------------------
# Fixtures: tiny sets built from tests/data
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "imp_random.pt"
    save_model(IMP(IMPConfig(num_blocks=3)), path)
    return path


@pytest.fixture(scope="module")
def pose_set(tmp_path_factory) -> Path:
    """The Herz-Jesu pair both ways (the reverse uses inv(T) and swapped K)."""
    root = tmp_path_factory.mktemp("pose_set")
    pair = _gt_pair()
    for name in (pair.name0, pair.name1):
        shutil.copy(DATA / name, root / name)
    lines = [
        _pose_line(pair.name0, pair.name1, pair.K0, pair.K1, pair.T_0to1),
        _pose_line(pair.name1, pair.name0, pair.K1, pair.K0, np.linalg.inv(pair.T_0to1)),
    ]
    (root / "pairs.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def homography_set(tmp_path_factory) -> Path:
    """An image and its warp by the known H_TEST."""
    root = tmp_path_factory.mktemp("homography_set")
    image = cv2.imread(str(DATA / "herzjesu_0.jpg"))
    height, width = image.shape[:2]
    cv2.imwrite(str(root / "a.png"), image)
    cv2.imwrite(str(root / "b.png"), cv2.warpPerspective(image, H_TEST, (width, height)))
    (root / "pairs.txt").write_text(f"a.png b.png {_numbers(H_TEST)}\n")
    return root


@pytest.fixture(scope="module")
def failing_set(tmp_path_factory) -> Path:
    """The good pair plus a pair with a blank image: no keypoints, so no pose can be estimated."""
    root = tmp_path_factory.mktemp("failing_set")
    pair = _gt_pair()
    for name in (pair.name0, pair.name1):
        shutil.copy(DATA / name, root / name)
    cv2.imwrite(str(root / "blank.png"), np.full((427, 640), 128, np.uint8))
    lines = [
        _pose_line(pair.name0, pair.name1, pair.K0, pair.K1, pair.T_0to1),
        _pose_line(pair.name0, "blank.png", pair.K0, pair.K1, pair.T_0to1),
    ]
    (root / "pairs.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def pose_report(pose_set, model_path):
    # No eimp: at 256 keypoints it prunes nothing (min_pool_keypoints), so it would equal imp.
    methods = ("imp", "mnn", "nnrt", ("imp-ablation", {"mode": "imp", "early_stop": False, "pose_guided": False}))
    return evaluate(pose_set, methods=methods, model=load_model(model_path), **FAST)


# --------------------------------------------------------------------------------------
# Pairs files
# --------------------------------------------------------------------------------------


def test_reads_pose_pairs():
    pairs = read_pairs(DATA / "pairs_with_gt.txt")
    assert pairs.kind == "pose" and len(pairs.pairs) == 1
    pair = pairs.pairs[0]
    assert (pair.name0, pair.name1) == ("herzjesu_0.jpg", "herzjesu_1.jpg")
    assert pair.K0.shape == (3, 3) and pair.K0[0, 0] == pytest.approx(574.8916667)
    assert pair.T_0to1.shape == (4, 4) and pair.T_0to1[2, 3] == pytest.approx(-2.491491731)
    assert pair.line == 1


def test_reads_homography_pairs_skipping_comments(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text(f"# a comment\n\na.png b.png {_numbers(H_TEST)}\nb.png c.png 1 0 0 0 1 0 0 0 1\n")
    pairs = read_pairs(path)
    assert pairs.kind == "homography" and len(pairs.pairs) == 2
    first = pairs.pairs[0]
    assert isinstance(first, HomographyPair) and first.line == 3
    np.testing.assert_allclose(first.H, H_TEST)


@pytest.mark.parametrize(
    "line, message",
    [
        ("a.png b.png 1 2 3", "5 columns"),
        ("a.png b.png", "no ground truth"),
        ("a.png b.png 1 0 0 0 1 0 0 0 x", "expected numbers"),
        ("a.png b.png 0 0 0 0 0 0 0 0 1", "singular"),
        ("a.png b.png 1 0 0 0 1 0 0 0 nan", "NaN"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path, line, message):
    path = tmp_path / "pairs.txt"
    path.write_text(f"a.png b.png {_numbers(np.eye(3))}\n{line}\n")
    with pytest.raises(ImpError, match=message) as excinfo:
        read_pairs(path)
    assert f"{path}:2" in str(excinfo.value)


def test_pose_line_checks(tmp_path):
    def parse_pair(line: str, where: str):
        """The one pair of a pairs file holding `line`, named so that errors start with `where` (f:1)."""
        path = tmp_path / where.split(":")[0]
        path.write_text(line + "\n")
        return read_pairs(path).pairs[0]

    pair = _gt_pair()
    good = _pose_line("a", "b", pair.K0, pair.K1, pair.T_0to1).split()
    assert isinstance(parse_pair(" ".join(good), "f:1"), PosePair)

    rotated = good.copy()
    rotated[2] = "1"
    with pytest.raises(ImpError, match="f:1: rot0 = 1 is not supported"):
        parse_pair(" ".join(rotated), "f:1")

    bad_K = good.copy()
    bad_K[4] = "-5"  # negative focal length
    with pytest.raises(ImpError, match="f:1: K0"):
        parse_pair(" ".join(bad_K), "f:1")

    bad_T = good.copy()
    bad_T[22] = "3"  # scales the first row of R
    with pytest.raises(ImpError, match="not a rotation"):
        parse_pair(" ".join(bad_T), "f:1")


def test_mixed_formats_and_missing_file(tmp_path):
    pair = _gt_pair()
    path = tmp_path / "pairs.txt"
    path.write_text(f"a b {_numbers(np.eye(3))}\n{_pose_line('a', 'b', pair.K0, pair.K1, pair.T_0to1)}\n")
    with pytest.raises(ImpError, match="pose pair in a file of homography pairs"):
        read_pairs(path)
    with pytest.raises(ImpError, match="not found"):
        read_pairs(tmp_path / "nothing.txt")


# --------------------------------------------------------------------------------------
# Baselines
# --------------------------------------------------------------------------------------


def _unit_descriptors(n: int, dim: int = 128, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).random((n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_mutual_nn_on_identical_descriptors_is_the_identity():
    d = _unit_descriptors(300)
    matches, scores = mutual_nn(d, d)
    np.testing.assert_array_equal(matches, np.stack([np.arange(300)] * 2, 1))
    np.testing.assert_allclose(scores, 1.0, atol=1e-5)


def test_mutual_nn_finds_a_permutation_from_torch_input():
    d = _unit_descriptors(200)
    perm = np.random.default_rng(1).permutation(200)
    matches, _ = mutual_nn(torch.from_numpy(d), torch.from_numpy(d[perm]))
    # desc1[j] = desc0[perm[j]], so row i matches the j with perm[j] == i.
    np.testing.assert_array_equal(perm[matches[:, 1]], matches[:, 0])
    assert len(matches) == 200


def test_chunking_does_not_change_the_answer():
    d0, d1 = _unit_descriptors(97, seed=2), _unit_descriptors(53, seed=3)
    whole = nearest_neighbours(d0, d1)
    chunked = nearest_neighbours(d0, d1, chunk_elements=7 * 53)  # 7 rows per chunk
    for a, b in zip((whole.nn01, whole.nn10), (chunked.nn01, chunked.nn10)):
        assert torch.equal(a, b)
    brute = ((d0[:, None] - d1[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(whole.nn01.numpy(), brute.argmin(1))
    np.testing.assert_array_equal(whole.nn10.numpy(), brute.argmin(0))


def test_ratio_test_rejects_ambiguous_matches():
    d0 = _unit_descriptors(50, seed=4)
    noise = np.random.default_rng(5).normal(0, 1e-3, d0.shape).astype(np.float32)
    # Image 1 holds a slightly perturbed copy of every descriptor and, for the first ten,
    # a second copy equally close: those ten are ambiguous.
    d1 = np.concatenate([d0 + noise, d0[:10] - noise[:10]])
    matches, scores = nn_ratio(d0, d1, ratio=0.8)
    assert set(matches[:, 0]) == set(range(10, 50))
    np.testing.assert_array_equal(matches[:, 1], matches[:, 0])
    assert np.all((scores > 0) & (scores <= 1))
    # Every one of them passes a ratio of 1 but the exact tie does not.
    tie = nn_ratio(d0, np.concatenate([d0, d0[:10]]), ratio=1.0)[0]
    assert set(tie[:, 0]) == set(range(10, 50))


def test_ratio_test_mutual_flag_and_edge_cases():
    d0 = _unit_descriptors(20, seed=6)
    # Two rows of image 0 share one nearest neighbour: the mutual check keeps only one.
    d0[1] = d0[0] + 1e-3
    d1 = d0[[0] + list(range(2, 20))]
    plain = nn_ratio(d0, d1, ratio=1.0)[0]
    mutual = nn_ratio(d0, d1, ratio=1.0, mutual=True)[0]
    assert len(mutual) == len(plain) - 1
    assert not np.any(mutual[:, 0] == 1)
    assert nn_ratio(d0, d0[:0])[0].shape == (0, 2)
    assert mutual_nn(d0[:0], d0)[0].shape == (0, 2)
    assert len(nn_ratio(d0, d0[:1])[0]) == 20  # a single candidate has no runner-up
    with pytest.raises(ImpError, match="descriptor sizes differ"):
        mutual_nn(d0, d0[:, :64])
    with pytest.raises(ImpError, match="ratio"):
        nn_ratio(d0, d0, ratio=1.5)


# --------------------------------------------------------------------------------------
# Method specifications
# --------------------------------------------------------------------------------------


def test_method_specs():
    spec = parse_method("imp:early_stop=false:num_blocks=2:guided_threshold=0.01")
    assert spec.base == "imp" and spec.name == "imp:early_stop=false:num_blocks=2:guided_threshold=0.01"
    assert spec.options == {"early_stop": False, "num_blocks": 2, "guided_threshold": 0.01}
    spec = parse_method(("imp-nopool", {"mode": "eimp", "pooling": False}))
    assert (spec.name, spec.base, spec.options) == ("imp-nopool", "eimp", {"pooling": False})
    assert parse_method("nnrt:ratio=0.9:mutual=true").options == {"ratio": 0.9, "mutual": True}
    for bad, message in [
        ("sift", "unknown method"),
        ("mnn:ratio=0.9", "unknown option"),
        ("imp:max_keypoints=100", "unknown option"),  # would change the shared keypoints
        ("imp:early_stop", "option=value"),
    ]:
        with pytest.raises(ImpError, match=message):
            parse_method(bad)
    with pytest.raises(ImpError, match="unique"):
        parse_methods(["mnn", "mnn"])
    assert [m.name for m in parse_methods("imp, nnrt:ratio=0.9")] == ["imp", "nnrt:ratio=0.9"]
    with pytest.raises(ImpError, match="no methods"):
        parse_methods(" , ")


def test_method_options_reach_the_matcher(model_path):
    specs = parse_methods(["imp", "imp:early_stop=false:pose_guided=false", "mnn"])
    methods = build_methods(specs, "rootsift", 256, 320, "cpu", None, load_model(model_path),
                            {"ransac_threshold": 2.0})
    plain, ablated, baseline = methods
    assert plain.matcher.options.early_stop and plain.matcher.options.pose_guided
    assert not ablated.matcher.options.early_stop and not ablated.matcher.options.pose_guided
    assert ablated.matcher.options.ransac_threshold == 2.0
    assert baseline.options.ransac_threshold == 2.0  # the baselines share the estimator settings


# --------------------------------------------------------------------------------------
# The metrics pipeline
# --------------------------------------------------------------------------------------


def test_pose_set_report(pose_report):
    (report,) = pose_report.sets
    names = ["imp", "mnn", "nnrt", "imp-ablation"]
    assert report.kind == "pose" and report.thresholds == (5.0, 10.0, 20.0)
    assert [s.method for s in report.summaries] == names
    assert len(report.records) == 2 * len(names)
    # Every method saw the same keypoints.
    for name0 in ("herzjesu_0.jpg", "herzjesu_1.jpg"):
        counts = {(r.num_keypoints0, r.num_keypoints1) for r in report.records if r.name0 == name0}
        assert len(counts) == 1
    for s in report.summaries:
        assert s.num_pairs == 2
        assert 0.0 <= s.precision <= 1.0 and 0.0 <= s.matching_score <= 1.0
        assert all(0.0 <= a <= 1.0 for a in s.auc)
        assert s.median_time_s > 0
    for name in ("mnn", "nnrt"):
        s = report.summary(name)
        assert s.mean_blocks == 0.0
        # An easy pair: descriptors alone give a good pose and mostly correct matches.
        assert s.failures == 0 and s.auc[2] > 0.8 and s.precision > 0.5
    assert 1.0 <= report.summary("imp").mean_blocks <= 3.0
    assert report.summary("imp-ablation").mean_blocks == 3.0


def test_pose_records_are_consistent(pose_report):
    for r in pose_report.sets[0].records:
        assert r.error == max(r.error_R, r.error_t)
        assert r.num_correct <= r.num_matches
        assert r.precision == pytest.approx(r.num_correct / r.num_matches if r.num_matches else 0.0)
        assert r.matching_score == pytest.approx(r.num_correct / r.num_keypoints0)


def test_reversed_pair_gives_the_same_accuracy(pose_report):
    # With inv(T) and swapped K the reverse pair is as easy; a convention error would fail it.
    records = [r for r in pose_report.sets[0].records if r.method == "mnn"]
    forward, backward = records
    assert forward.error < 2.0 and backward.error < 2.0
    assert backward.precision > 0.5


def test_json_form(pose_report, tmp_path):
    path = tmp_path / "out" / "report.json"
    write_json(pose_report, path)
    data = json.loads(path.read_text())
    assert data == json.loads(json.dumps(report_to_dict(pose_report)))
    (entry,) = data["sets"]
    assert entry["kind"] == "pose" and len(entry["pairs"]) == 8
    assert set(entry["methods"][0]["auc"]) == {"5", "10", "20"}
    assert data["settings"]["max_keypoints"] == 256
    assert data["settings"]["methods"][3] == {
        "name": "imp-ablation", "base": "imp", "options": {"early_stop": False, "pose_guided": False}
    }


def test_homography_chain_with_known_warp(homography_set):
    report = evaluate(homography_set, methods=("mnn", "nnrt"), **FAST)
    (set_report,) = report.sets
    assert set_report.kind == "homography" and set_report.thresholds == (3.0, 5.0, 10.0)
    for r in set_report.records:
        # Corner error of the estimate from mutual NN on a 640 px image: well under 3 px.
        assert r.error < 3.0, r
        assert r.precision > 0.5 and r.matching_score > 0.2
        assert r.error_R is None and r.error_t is None
    assert set_report.summary("mnn").auc[2] > 0.7


def test_homography_of_a_wrong_ground_truth_scores_low(homography_set, tmp_path):
    # Same images, a ground truth shifted by 40 px: the chain must notice.
    for name in ("a.png", "b.png"):
        shutil.copy(homography_set / name, tmp_path / name)
    wrong = H_TEST.copy()
    wrong[0, 2] += 40.0
    (tmp_path / "pairs.txt").write_text(f"a.png b.png {_numbers(wrong)}\n")
    (r,) = evaluate(tmp_path, methods=("mnn",), **FAST).sets[0].records
    assert r.error > 20.0 and r.precision < 0.1


def test_failed_estimate_counts_as_failure(failing_set, model_path):
    # One block keeps the random model cheap; the failure path is the same.
    report = evaluate(failing_set, methods=("mnn", ("imp", {"num_blocks": 1})), weights=model_path, **FAST)
    (set_report,) = report.sets
    for method in ("mnn", "imp"):
        good, failed = [r for r in set_report.records if r.method == method]
        assert math.isfinite(good.error) and not good.failed
        assert failed.failed and failed.num_matches == 0 and failed.precision == 0.0
        summary = set_report.summary(method)
        assert summary.num_pairs == 2 and summary.failures == 1
        # The failure stays in the denominator: half the AUC of the good pair alone.
        assert summary.auc == pytest.approx(pose_auc([good.error, math.inf], (5, 10, 20)))
        assert summary.auc[2] == pytest.approx(pose_auc([good.error], (20,))[0] / 2)
    data = report_to_dict(report)
    failed_json = [p for p in data["sets"][0]["pairs"] if p["failed"]]
    assert len(failed_json) == 2 and all(p["error"] is None for p in failed_json)
    console = Console(width=200, record=True)
    console.print(set_table(set_report))
    assert console.export_text().count("1/2") == 2  # the failures column


def test_missing_image_is_reported_before_any_work(tmp_path):
    (tmp_path / "pairs.txt").write_text(f"a.png missing.png {_numbers(np.eye(3))}\n")
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(ImpError, match=r"pairs.txt:1: image not found: .*missing.png"):
        evaluate(tmp_path, methods=("mnn",), **FAST)


def test_unknown_matcher_option():
    with pytest.raises(ImpError, match="unknown matcher option"):
        evaluate(DATA / "pairs_with_gt.txt", methods=("mnn",), early_stopping=False, **FAST)


# --------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------


def _cli() -> click.Group:
    group = click.Group("imp")
    group.add_command(eval_command)
    return group


def test_command_prints_a_table_per_set_and_writes_json(pose_set, homography_set, model_path, tmp_path):
    out = tmp_path / "eval.json"
    args = ["eval", str(pose_set), str(homography_set), "--methods", "imp:num_blocks=1,mnn,nnrt:ratio=0.9",
            "--max-keypoints", "256", "--resize", "320", "--weights", str(model_path), "--json", str(out)]
    result = CliRunner().invoke(_cli(), args)
    assert result.exit_code == 0, result.output
    assert "AUC@20" in result.output and "AUC@10px" in result.output
    for name in ("imp:num_blocks=1", "mnn", "nnrt:ratio=0.9", "median", "precision"):
        assert name in result.output
    data = json.loads(out.read_text())
    assert [s["kind"] for s in data["sets"]] == ["pose", "homography"]


def test_command_error_is_one_line(tmp_path):
    result = CliRunner().invoke(eval_command, [str(tmp_path / "nowhere"), "--methods", "mnn", "--quiet"])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "evaluation set not found" in result.output
    result = CliRunner().invoke(eval_command, [str(tmp_path), "--methods", "sift", "--quiet"])
    assert result.exit_code == 1 and "unknown method" in result.output


def test_feature_weights_reach_the_baselines_extractor(pose_set, tmp_path) -> None:
    """--feature-weights is the extractor's file for every method, baselines alone included."""
    result = CliRunner().invoke(eval_command, [str(pose_set), "--methods", "mnn", "--features", "superpoint",
                                               "--feature-weights", str(tmp_path / "nosuch.pth"), "--quiet"])
    assert result.exit_code != 0 and "nosuch.pth" in result.output
    # Without the option the report's settings are as before.
    out = tmp_path / "r.json"
    result = CliRunner().invoke(eval_command, [str(pose_set), "--methods", "mnn", "--max-keypoints", "256",
                                               "--resize", "320", "--json", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "feature_weights" not in json.loads(out.read_text())["settings"]["matcher_options"]
