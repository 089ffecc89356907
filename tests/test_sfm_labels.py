"""Training labels from an SfM model: tracks give matches, projections give unmatched keypoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

from impcli import ImpError
from impcli.datasets.sfm import (
    COLMAP_OFFSET,
    PairCandidate,
    SfmModel,
    SfmView,
    covisible_pairs,
    draw_pairs,
    label_pair,
    sfm_records,
)
from impcli.features.base import Features
from impcli.reconstruction.scoring import CameraPose


def _rotation_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _view(name: str, R: np.ndarray, t: np.ndarray, keypoints: np.ndarray, ids: np.ndarray) -> SfmView:
    # f = 100, principal point (50, 50) in COLMAP's convention, 100 x 100 pixels.
    return SfmView(name, "SIMPLE_PINHOLE", np.array([100.0, 50.0, 50.0]), (100, 100), CameraPose(R, t),
                   np.asarray(keypoints, np.float64), np.asarray(ids, np.int64))


@pytest.fixture()
def model() -> SfmModel:
    """Two cameras at the origin and 1 unit to the right, looking down +z at points at depth 10.

    Point 1 at (0, 0, 10) lands at (50, 50) in a and (40, 50) in b; point 2 at (2, 0, 10) at
    (70, 50) and (60, 50); point 3 at (-4.5, 0, 10) at (5, 50) in a and outside b (x = -5).
    """
    points = {1: np.array([0.0, 0.0, 10.0]), 2: np.array([2.0, 0.0, 10.0]), 3: np.array([-4.5, 0.0, 10.0]),
              4: np.array([1.0, 2.0, 10.0])}
    t_b = np.array([-1.0, 0.0, 0.0])  # camera centre at x = +1
    a = _view("a.jpg", np.eye(3), np.zeros(3),
              # kp0: point 1 | kp1: point 2 | kp2: point 3 | kp3: untriangulated | kp4: point 4, 5 px off
              [[50, 50], [70, 50], [5, 50], [20, 20], [60 + 5, 70]], [1, 2, 3, -1, 4])
    b = _view("b.jpg", np.eye(3), t_b,
              # kp0: point 2 | kp1: point 1 | kp2: a keypoint of no track near point 4's projection
              [[60, 50], [40, 50], [52, 72]], [2, 1, -1])
    return SfmModel({"a.jpg": a, "b.jpg": b}, points)


def test_projection_by_hand(model: SfmModel) -> None:
    uv, front = model.views["b.jpg"].project(np.array([[0.0, 0.0, 10.0], [0.0, 0.0, -10.0]]))
    np.testing.assert_allclose(uv[0], [40.0, 50.0])
    assert front.tolist() == [True, False]


def test_tracks_are_matches_and_projections_decide_unmatched(model: SfmModel) -> None:
    labels = label_pair(model, "a.jpg", "b.jpg", match_px=3.0, unmatched_px=8.0)
    assert sorted(map(tuple, labels.matches.tolist())) == [(0, 1), (1, 0)]
    # kp2 of a: its point falls outside b. kp3: no 3D point, ignored. kp4: 5 px from its own
    # point's reprojection in a (over 3 px), ignored.
    assert labels.unmatched0.tolist() == [False, False, True, False, False]
    # Every keypoint of b is matched or untriangulated: nothing is surely unmatched.
    assert labels.unmatched1.tolist() == [False, False, False]


def test_a_visible_point_is_unmatched_only_far_from_every_keypoint(model: SfmModel) -> None:
    a = model.views["a.jpg"]
    a.keypoints[4] = [60.0, 70.0]  # now on point 4: (1, 2, 10) lands at (60, 70) in a, (50, 70) in b
    # b's keypoint (52, 72) of no track is 2.83 px from that projection: maybe a counterpart.
    assert not label_pair(model, "a.jpg", "b.jpg", unmatched_px=8.0).unmatched0[4]
    assert label_pair(model, "a.jpg", "b.jpg", unmatched_px=2.5).unmatched0[4]


def test_pairs_carry_their_relative_rotation() -> None:
    a = _view("a", np.eye(3), np.zeros(3), [[50, 50]], [1])
    b = _view("b", _rotation_y(30.0), np.array([0.0, 0.0, 1.0]), [[50, 50]], [1])
    (pair,) = covisible_pairs(SfmModel({"a": a, "b": b}, {1: np.array([0.0, 0.0, 10.0])}), min_shared=1)
    assert pair.rotation_deg == pytest.approx(30.0)


def test_pairs_are_drawn_across_rotation_bins() -> None:
    candidates = [PairCandidate(f"a{i}", f"b{i}", 100, 5.0) for i in range(20)]
    candidates += [PairCandidate(f"w{i}", f"x{i}", 40, 50.0) for i in range(3)]
    picked = draw_pairs(candidates, max_pairs=6, seed=0)
    assert len(picked) == 6
    assert sum(c.rotation_deg > 40 for c in picked) == 3  # every wide pair, not 6 easy ones
    assert draw_pairs(candidates, 6, seed=0) == picked
    assert len(draw_pairs(candidates, 100)) == 23


def test_covisible_pairs(model: SfmModel) -> None:
    (pair,) = covisible_pairs(model, min_shared=2)
    assert (pair.name0, pair.name1, pair.shared_points) == ("a.jpg", "b.jpg", 2)
    assert covisible_pairs(model, min_shared=3) == []


def test_records_carry_our_keypoints_and_refuse_others(model: SfmModel) -> None:
    def features(name: str) -> Features:
        v = model.views[name]
        n = len(v.keypoints)
        return Features((v.keypoints - COLMAP_OFFSET).astype(np.float32), np.ones(n, np.float32),
                        np.zeros((n, 8), np.float32), v.size)

    (record,) = sfm_records(model, [PairCandidate("a.jpg", "b.jpg", 2, 5.7)], features)
    np.testing.assert_allclose(record["K0"], [[100, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    np.testing.assert_allclose(record["t"], [-1.0, 0.0, 0.0])
    assert len(record["matches"]) == 2

    def shifted(name: str) -> Features:
        f = features(name)
        return Features(f.keypoints + 2.0, f.scores, f.descriptors, f.image_size)

    with pytest.raises(ImpError, match="not those the model was built from"):
        sfm_records(model, [PairCandidate("a.jpg", "b.jpg", 2, 5.7)], shifted)


def test_unsupported_camera_models_are_refused() -> None:
    with pytest.raises(ImpError, match="OPENCV_FISHEYE"):
        SfmView("x", "OPENCV_FISHEYE", np.zeros(8), (10, 10), CameraPose(np.eye(3), np.zeros(3)), np.zeros((0, 2)),
                np.zeros(0))


def test_a_photo_folder_becomes_a_training_cache(tmp_path) -> None:
    """Five fountain-P11 views: reconstruct, label, and the labels agree with the model's poses."""
    pytest.importorskip("pycolmap", reason='SfM labelling needs pycolmap: pip install -e ".[colmap]"')
    from pathlib import Path

    import json

    from impcli.datasets.cache import load_cache
    from impcli.datasets.sfm import build_sfm_cache

    from impcli.reconstruction import MapperOptions

    photos = Path(__file__).parent / "data" / "sfm_fountain" / "images"
    matcher = {"mode": "eimp", "max_keypoints": 512, "resize": None, "threads": 1}
    report = build_sfm_cache(photos, tmp_path / "cache", tmp_path / "work", matcher, max_pairs=6, min_shared=20,
                             mapper=MapperOptions(threads=1))
    # No intrinsics are given (as for any photo collection): most views register.
    assert report.images == 5 and report.registered >= 4
    assert report.candidate_pairs >= 6 and report.pairs == 6
    _check_labels(load_cache(tmp_path / "cache"), 6)
    # A second run over the same folders reuses the reconstruction and the shards.
    again = build_sfm_cache(photos, tmp_path / "cache", tmp_path / "work", matcher, max_pairs=6, min_shared=20,
                            mapper=MapperOptions(threads=1))
    assert again.pairs == 6
    # Other keypoints on the cameras of that model: triangulated into it, not mapped again.
    other = {**matcher, "mode": "imp", "max_keypoints": 384}
    known = build_sfm_cache(photos, tmp_path / "cache384", tmp_path / "work384", other, max_pairs=6, min_shared=20,
                            mapper=MapperOptions(threads=1), reference=tmp_path / "work" / "model")
    assert known.registered == report.registered and known.pairs == 6
    labels = load_cache(tmp_path / "cache384")
    _check_labels(labels, 6)
    assert max(len(labels[k]["keypoints0"]) for k in range(6)) <= 384
    spec = json.loads((tmp_path / "cache384" / "cache.json").read_text())
    assert spec["reference"] == str(tmp_path / "work" / "model") and spec["max_keypoints"] == 384


def _check_labels(pairs, count: int) -> None:
    from impcli.geometry.epipolar import essential_from_pose, fundamental_from_essential, sampson_distance

    assert len(pairs) == count
    unmatched = 0
    for k in range(len(pairs)):
        item = pairs[k]
        m = item["matches"]
        assert len(m) >= 20
        unmatched += int(item["unmatched0"].sum() + item["unmatched1"].sum())
        # Both ends of a label are our keypoints, and our convention: the model's own poses
        # and intrinsics put them within a few pixels of each other's epipolar lines.
        F = fundamental_from_essential(essential_from_pose(item["R"], item["t"]), item["K0"], item["K1"])
        d = np.sqrt(sampson_distance(F, item["keypoints0"][m[:, 0]], item["keypoints1"][m[:, 1]]))
        assert np.median(d) < 1.0 and np.all(d < 6.0)
        assert not (item["unmatched0"][m[:, 0]].any() or item["unmatched1"][m[:, 1]].any())
    assert unmatched > 0


def test_imp_data_sfm_labels_each_folder_and_goes_on_past_a_bad_one(tmp_path) -> None:
    pytest.importorskip("pycolmap", reason='SfM labelling needs pycolmap: pip install -e ".[colmap]"')
    import json
    import shutil
    from pathlib import Path

    from click.testing import CliRunner

    from impcli.cli.main import cli

    photos = tmp_path / "fountain"
    shutil.copytree(Path(__file__).parent / "data" / "sfm_fountain" / "images", photos)
    empty = tmp_path / "empty"
    empty.mkdir()
    result = CliRunner().invoke(cli, ["data", "sfm", str(empty), str(photos), "--out", str(tmp_path / "cache"),
                                      "--max-keypoints", "512", "--resize", "0", "--mode", "eimp", "--threads", "1",
                                      "--max-pairs", "4", "--min-shared", "20", "--json", str(tmp_path / "r.json"),
                                      "--quiet"])
    assert result.exit_code == 2, result.output  # one folder failed, the other was labelled
    report = json.loads((tmp_path / "r.json").read_text())
    assert list(report["failed"]) == ["empty"] and "no images" in report["failed"]["empty"]
    (scene,) = report["scenes"]
    assert scene["scene"] == "fountain" and scene["pairs"] == 4
    assert len(list((tmp_path / "cache" / "fountain").glob("shard_*.npz"))) == 1
    assert "fountain" in result.output
    # --reference: a folder of models by photo folder name (this run's work root), or a model.
    base = ["data", "sfm", str(photos), "--max-keypoints", "384", "--resize", "0", "--threads", "1",
            "--max-pairs", "4", "--min-shared", "20", "--quiet"]
    result = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "known"), "--reference",
                                      str(tmp_path / "cache" / ".sfm"), "--json", str(tmp_path / "k.json")])
    assert result.exit_code == 0, result.output
    (scene,) = json.loads((tmp_path / "k.json").read_text())["scenes"]
    assert scene["registered"] == report["scenes"][0]["registered"] and scene["pairs"] == 4
    result = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "none"), "--reference", str(empty),
                                      "--json", str(tmp_path / "n.json")])
    assert result.exit_code == 2  # the folder failed, with the reason
    assert "no reference model for fountain" in json.loads((tmp_path / "n.json").read_text())["failed"]["fountain"]
    result = CliRunner().invoke(cli, [*base, str(empty), "--out", str(tmp_path / "two"), "--reference",
                                      str(tmp_path / "cache" / ".sfm" / "fountain" / "model")])
    assert result.exit_code == 1 and "is one model" in result.output
