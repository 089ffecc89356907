"""Reconstruction end to end on five 480 px views of fountain-P11, and its failure modes.

Needs pycolmap (the [colmap] extra); skipped with the reason when it is missing. The
reconstruction runs once per module (about 10 s on one core) and the tests read its outputs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from impcli import ImpError
from impcli.cli.main import cli
from impcli.datasets.scenes import read_cameras
from impcli.reconstruction import CameraOptions, MapperOptions, map_database, reconstruct, score_reconstruction
from impcli.reconstruction.cameras import CameraPrior, assign_cameras, camera_priors, shares_camera
from impcli.reconstruction.evaluate import evaluate_sfm, read_truth
from impcli.reconstruction.mapping import import_pycolmap
from conftest import load_tool

pycolmap = pytest.importorskip("pycolmap", reason='reconstruction needs pycolmap: pip install -e ".[colmap]"')

SCENE = Path(__file__).parent / "data" / "sfm_fountain"
MATCHER = {"mode": "eimp", "max_keypoints": 512, "resize": None, "threads": 1}


class Stages:
    """A Progress that records each stage and its number of items."""

    def __init__(self) -> None:
        self.stages: list[tuple[str, int]] = []

    def start(self, stage: str, total: int) -> None:
        self.stages.append((stage, total))

    def update(self, note: str) -> None:
        pass

    def advance(self) -> None:
        pass


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Our pipeline on the scene with its true intrinsics, one shared camera."""
    out = tmp_path_factory.mktemp("reconstruction")
    known = {name: K for name, (K, R, t) in read_cameras(SCENE / "cameras.txt").items()}
    stages = Stages()
    result = reconstruct(SCENE / "images", out, MATCHER, cameras=CameraOptions(known=known),
                         mapper=MapperOptions(threads=1), progress=stages)
    return out, result, stages


def test_every_image_registers_close_to_the_truth(run):
    out, result, _ = run
    assert result.mapping.registered == 5 and result.mapping.unregistered == []
    truth, _ = read_truth(SCENE)
    score = score_reconstruction(result.mapping.poses, truth)
    assert score.auc[2] > 0.9  # AUC@5 deg: the true cameras are recovered
    assert score.median_centre_error < 0.05  # metres, on a scene some 10 m across


def test_outputs_binary_text_and_summary(run):
    out, result, stages = run
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (out / "model" / name).is_file()
    assert "PINHOLE" in (out / "model-text" / "cameras.txt").read_text()
    assert (out / "topview.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 5 and summary["cameras"] == 1 and summary["pairs"] == 10
    assert summary["points"] == result.mapping.points > 100
    assert summary["mean_track_length"] > 2 and 0 < summary["mean_reprojection_error_px"] < 2
    assert set(summary["time_s"]) == {"features", "pairs", "matching", "database", "mapping", "total"}
    assert [s for s, _ in stages.stages] == ["features", "pairs", "matching", "database", "mapping"]
    assert len((out / "pairs.txt").read_text().splitlines()) == 10


def test_a_rerun_resumes_from_the_cache(run):
    out, _, _ = run
    stages = Stages()
    again = reconstruct(SCENE / "images", out, MATCHER, cameras=CameraOptions(known=_known()),
                        mapper=MapperOptions(threads=1), progress=stages)
    assert ("features", 0) in stages.stages  # no image extracted again
    assert again.mapping.registered == 5


def _known() -> dict[str, np.ndarray]:
    return {name: K for name, (K, R, t) in read_cameras(SCENE / "cameras.txt").items()}


def test_per_image_cameras(tmp_path):
    priors = camera_priors(SCENE / "images", ["0003.jpg", "0004.jpg"])
    assert all(p.source == "default" and p.size == (480, 320) for p in priors.values())
    assert shares_camera("auto", priors) and not shares_camera("per-image", priors)
    database = tmp_path / "database.db"
    _database_with_images(database, 3)
    three = {f"{i}.jpg": CameraPrior((64, 48), None, "default") for i in range(3)}
    assert assign_cameras(database, three, shared=False) == 3
    assert assign_cameras(database, three, shared=True) == 1
    db = pycolmap.Database.open(str(database))
    try:
        assert db.num_cameras() == 1 and {image.camera_id for image in db.read_all_images()} == {1}
        assert db.num_frames() == 3 and db.num_keypoints() == 3 * 20  # images keep their keypoints
    finally:
        db.close()


def _database_with_images(path: Path, count: int) -> None:
    from impcli.io.colmap import ColmapImage, write_colmap_database

    rng = np.random.default_rng(0)
    write_colmap_database(path, [ColmapImage(f"{i}.jpg", (64, 48), rng.uniform(0, 48, (20, 2))) for i in range(count)], [])


def test_no_reconstruction_is_one_error_with_the_reason(tmp_path):
    database = tmp_path / "database.db"
    _database_with_images(database, 3)
    with pytest.raises(ImpError, match="no reconstruction: no image pair has 15 or more verified matches"):
        map_database(database, tmp_path, tmp_path / "out")


def test_mapper_choice_is_checked():
    with pytest.raises(ImpError, match="--mapper"):
        MapperOptions(mapper="hierarchical")


def test_missing_pycolmap_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now raises ImportError
    with pytest.raises(ImpError, match=r'pip install -e "\.\[colmap\]"'):
        import_pycolmap()


def test_colmap_baseline_row(tmp_path):
    rows = evaluate_sfm([SCENE], ["colmap"], mapper=MapperOptions(threads=1), out=tmp_path)
    (row,) = rows
    assert row.error is None and row.score.registered == 5 and row.score.auc[2] > 0.9
    assert row.points > 100 and (tmp_path / "sfm_fountain" / "colmap" / "model" / "points3D.bin").is_file()


def test_cli_reconstruct_resumes_and_prints_the_summary(run):
    out, _, _ = run
    result = CliRunner().invoke(cli, ["reconstruct", str(SCENE / "images"), "--out", str(out), "--cameras",
                                      str(SCENE / "cameras.txt"), "--mode", "eimp", "--max-keypoints", "512",
                                      "--resize", "0", "--threads", "1", "--mapper-threads", "1", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 5 and summary["time_s"]["features"] < 5  # cached: nothing extracted


def test_cli_reconstruct_bad_input_is_one_line(tmp_path):
    result = CliRunner().invoke(cli, ["reconstruct", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1 and "image folder not found" in result.output
    result = CliRunner().invoke(cli, ["reconstruct", str(SCENE / "images"), "--out", str(tmp_path / "o"),
                                      "--pairs", "nearest:3"])
    assert result.exit_code == 1 and "--pairs nearest:3" in result.output


def test_eval_sfm_table(run, tmp_path):
    # --sfm-out lays models out as scene/method: point it at a copy of the module's run to reuse its matches.
    import shutil

    out, _, _ = run
    shutil.copytree(out, tmp_path / "sfm_fountain" / "eimp")
    result = CliRunner().invoke(cli, ["eval", "--sfm", str(SCENE), "--methods", "eimp", "--max-keypoints", "512",
                                      "--resize", "0", "--sfm-out", str(tmp_path), "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    assert "5 / 5" in result.output and "AUC @1 / 2 / 5 deg" in result.output
    (row,) = json.loads((tmp_path / "r.json").read_text())["sfm"]
    assert row["method"] == "eimp" and row["registered"] == 5 and row["auc"]["5"] > 0.9


def test_global_mapper_on_the_same_database(run, tmp_path):
    out, _, _ = run
    result = map_database(out / "database.db", SCENE / "images", tmp_path,
                          MapperOptions(mapper="global", refine_intrinsics=False, threads=1))
    assert result.registered == 5 and result.points > 100
    assert (tmp_path / "model" / "images.bin").is_file()


def test_retrieval_pairs_reuse_the_cache_and_keep_the_verified_pairs(run, tmp_path):
    import shutil

    from impcli.reconstruction import retrieval_recall, verified_inliers

    out, _, _ = run
    for name in ("features.h5", "matches.h5"):
        shutil.copy(out / name, tmp_path / name)
    stages = Stages()
    result = reconstruct(SCENE / "images", tmp_path, MATCHER, pairs="retrieval:2", cameras=CameraOptions(known=_known()),
                         mapper=MapperOptions(threads=1), progress=stages)
    assert 5 <= len(result.pairs) < 10 and ("features", 0) in stages.stages
    assert result.mapping.registered == 5
    # The exhaustive run's matches say which pairs really overlap; retrieval keeps most of them.
    assert retrieval_recall(result.pairs, verified_inliers(out / "matches.h5"), min_inliers=50) >= 0.6


def test_cached_matches_with_other_intrinsics_are_refused(run, tmp_path):
    import shutil

    out, _, _ = run
    for name in ("features.h5", "matches.h5"):
        shutil.copy(out / name, tmp_path / name)
    with pytest.raises(ImpError, match="other intrinsics"):
        reconstruct(SCENE / "images", tmp_path, MATCHER, cameras=CameraOptions(use_exif=False),
                    mapper=MapperOptions(threads=1))


def test_a_corrupt_image_is_listed_not_fatal(run, tmp_path):
    import shutil

    out, _, _ = run
    images = tmp_path / "images"
    shutil.copytree(SCENE / "images", images)
    (images / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    for name in ("features.h5", "matches.h5"):
        shutil.copy(out / name, tmp_path / name)
    result = reconstruct(images, tmp_path, MATCHER, cameras=CameraOptions(known=_known()), mapper=MapperOptions(threads=1))
    assert list(result.failed_images) == ["broken.jpg"] and result.mapping.registered == 5
    assert result.mapping.unregistered == ["broken.jpg"]
    assert json.loads((tmp_path / "summary.json").read_text())["failed_images"].keys() == {"broken.jpg"}


def test_imp_viz_draws_a_model_from_above(run, tmp_path):
    out, _, _ = run
    target = tmp_path / "top.png"
    result = CliRunner().invoke(cli, ["viz", str(out / "model"), "--out", str(target)])
    assert result.exit_code == 0, result.output
    from PIL import Image

    assert Image.open(target).size[0] > 100 and "Wrote" in result.output
    # A folder that holds no model is one error line.
    result = CliRunner().invoke(cli, ["viz", str(tmp_path), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 1 and "holds no COLMAP model" in result.output


def test_triangulation_into_a_reference_keeps_its_cameras(run, tmp_path, monkeypatch):
    """Other keypoints (IMP, 384 per image) triangulated into the module's model: hloc's
    triangulation. Poses and intrinsics are the reference's, exactly; the points are new."""
    import impcli.reconstruction.mapping as mapping
    import impcli.reconstruction.pipeline as pipeline

    out, result, _ = run
    original, reads = mapping.read_model, []

    def counted(model_dir):
        reads.append(model_dir)
        return original(model_dir)

    monkeypatch.setattr(pipeline, "read_model", counted)
    monkeypatch.setattr(mapping, "read_model", counted)
    stages = Stages()
    matcher = {**MATCHER, "mode": "imp", "max_keypoints": 384}
    again = reconstruct(SCENE / "images", tmp_path, matcher, mapper=MapperOptions(threads=1), progress=stages,
                        reference=out / "model")
    assert again.mapping.registered == 5 and again.mapping.unregistered == []
    assert again.mapping.points > 100 and again.mapping.mean_reprojection_error < 2
    for name, pose in result.mapping.poses.items():
        assert np.array_equal(again.mapping.poses[name].R, pose.R) and np.array_equal(again.mapping.poses[name].t, pose.t)
    ours, theirs = pycolmap.Reconstruction(str(tmp_path / "model")), pycolmap.Reconstruction(str(out / "model"))
    assert [c.params.tolist() for c in ours.cameras.values()] == [c.params.tolist() for c in theirs.cameras.values()]
    assert max(len(image.points2D) for image in ours.images.values()) <= 384  # our keypoints, not the reference's
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["reference"] == str(out / "model") and summary["cameras"] == 1
    assert stages.stages[-1] == ("mapping", 1)
    assert reads == [out / "model"]  # the reference is read once


def test_a_reference_of_other_photos_is_one_error(run, tmp_path):
    import shutil

    out, _, _ = run
    images = tmp_path / "images"
    shutil.copytree(SCENE / "images", images)
    (images / "0003.jpg").unlink()  # the reference holds an image this run does not
    with pytest.raises(ImpError, match=r"holds 1 image\(s\) this run has no features for \(0003.jpg\)"):
        reconstruct(images, tmp_path / "o", MATCHER, mapper=MapperOptions(threads=1), reference=out / "model")
    with pytest.raises(ImpError, match="cannot read the model"):
        reconstruct(SCENE / "images", tmp_path / "o2", MATCHER, reference=tmp_path)
    result = CliRunner().invoke(cli, ["reconstruct", str(SCENE / "images"), "--out", str(tmp_path / "o3"),
                                      "--reference", str(out / "model"), "--K", "500,500,240,160", "--mapper", "global"])
    assert result.exit_code == 1 and "drop --K, --mapper" in result.output
    result = CliRunner().invoke(cli, ["reconstruct", str(SCENE / "images"), "--out", str(tmp_path / "o4"),
                                      "--reference", str(out / "model"), "--max-keypoints", "256", "--resize", "0",
                                      "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert f"kept from {out / 'model'}" in result.output and "registered: 5 / 5" in result.output


def test_a_failed_pycolmap_check_in_triangulation_is_one_error(run, tmp_path, monkeypatch):
    import shutil

    from impcli.reconstruction import triangulate_database

    out, _, _ = run
    shutil.copy(out / "database.db", tmp_path / "database.db")

    def failing(*args, **kwargs):
        raise ValueError("[reconstruction.cc:302] Check failed: existing_camera.model_id == camera.model_id\nmore")

    monkeypatch.setattr(pycolmap, "triangulate_points", failing)
    with pytest.raises(ImpError, match=r"triangulation into .* failed: \[reconstruction.cc:302\] Check failed"):
        triangulate_database(tmp_path / "database.db", SCENE / "images", tmp_path / "o", out / "model")


def test_a_reconstruction_matches_without_pose_guided_matching_unless_asked(run, monkeypatch, tmp_path):
    from impcli.batch import MatchStore
    from impcli.pipeline.options import MatcherOptions
    from impcli.reconstruction.pipeline import reconstruction_matcher

    out, _, _ = run
    # The module's run gave keyword arguments: its matches were made with the reconstruction default.
    assert MatchStore.open(out / "matches.h5").settings["pose_guided"] is False
    assert reconstruction_matcher({**MATCHER, "pose_guided": True}).options.pose_guided is True
    assert reconstruction_matcher(MatcherOptions(**MATCHER)).options.pose_guided is True  # options as given

    seen = []

    def fake_reconstruct(images, out_dir, matcher, **kwargs):
        seen.append(matcher.options.pose_guided)
        raise ImpError("stop here")

    monkeypatch.setattr("impcli.reconstruction.reconstruct", fake_reconstruct)
    base = ["reconstruct", str(SCENE / "images"), "--out", str(tmp_path / "o"), "--max-keypoints", "64", "-q"]
    for extra in ([], ["--pose-guided"]):
        result = CliRunner().invoke(cli, base + extra)
        assert result.exit_code == 1 and "stop here" in result.output
    assert seen == [False, True]


def test_labelling_keeps_pose_guided_matching(monkeypatch, tmp_path):
    # Training labels come from a reconstruction too, but keep pair matching's defaults (the
    # caches built so far were made so): keyword arguments reach reconstruct as a Matcher.
    from impcli.datasets.sfm import build_sfm_cache

    seen = []

    def fake_reconstruct(photos, work, matcher, **kwargs):
        seen.append(matcher.options.pose_guided)
        raise ImpError("stop here")

    monkeypatch.setattr("impcli.reconstruction.reconstruct", fake_reconstruct)
    with pytest.raises(ImpError, match="stop here"):
        build_sfm_cache(SCENE / "images", tmp_path / "cache", tmp_path / "work", dict(MATCHER))
    assert seen == [True]


def test_a_photo_the_reference_lacks_is_listed_unregistered(run, tmp_path):
    # Triangulation registers no new image: one the reference lacks keeps a camera of its own
    # in the database (the export's) and is reported, not fatal.
    import shutil

    out, _, _ = run
    images = tmp_path / "images"
    shutil.copytree(SCENE / "images", images)
    shutil.copy(images / "0003.jpg", images / "0003_copy.jpg")
    again = reconstruct(images, tmp_path / "o", MATCHER, mapper=MapperOptions(threads=1), reference=out / "model")
    assert again.mapping.registered == 5 and again.mapping.unregistered == ["0003_copy.jpg"]
    db = pycolmap.Database.open(str(tmp_path / "o" / "database.db"))
    try:
        cameras = {image.name: image.camera_id for image in db.read_all_images()}
    finally:
        db.close()
    reference = pycolmap.Reconstruction(str(out / "model"))
    assert cameras["0003_copy.jpg"] not in reference.cameras
    assert {cameras[image.name] for image in reference.images.values()} == set(reference.cameras)


def test_the_sfm_noise_tool_reproduces_a_run_with_nothing_left_out(run, capsys):
    out, result, _ = run
    tool = load_tool("sfm_noise")
    truth, _ = read_truth(SCENE)
    expected = score_reconstruction(result.mapping.poses, truth)
    # One mapper thread, as the run was mapped: COLMAP's multi-threaded mapping is not repeatable.
    assert tool.main([str(SCENE), str(out), "--drop", "0", "--draws", "1", "--threads", "1"]) == 0
    assert f"AUC@1 {100 * expected.auc[0]:.2f} +- 0.00" in capsys.readouterr().out


def test_the_match_precision_tool_counts_every_verified_match(run, capsys):
    import re

    out, _, _ = run
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        verified = sum(len(g.inlier_matches) for g in db.read_two_view_geometries()[1])
    finally:
        db.close()
    assert load_tool("match_precision").main([str(SCENE), str(out / "database.db")]) == 0
    line = capsys.readouterr().out
    assert f"{verified:,} verified matches" in line
    median = float(re.search(r"median ([0-9.]+) px", line).group(1))
    assert 0 < median < 1  # matches of a good reconstruction lie close to the true epipolar lines


def test_the_sfm_agreement_tool_scores_models_against_the_truth_and_each_other(run, capsys):
    import re

    out, result, _ = run
    truth, _ = read_truth(SCENE)
    expected = score_reconstruction(result.mapping.poses, truth)
    model = out / "model"
    assert load_tool("sfm_agreement").main([str(SCENE), str(model), str(model), "--ba-from-truth"]) == 0
    lines = capsys.readouterr().out.splitlines()
    against_truth = [line for line in lines if line.startswith(f"{model} against the truth")]
    assert len(against_truth) == 2 and f"AUC@1 {100 * expected.auc[0]:.1f}," in against_truth[0]
    # A model against itself: no error at all, and no centre error in borrowed units.
    (itself,) = [line for line in lines if line.startswith(f"{model} against {model}")]
    assert "AUC@1 100.0, mean pair error 0.0000 deg" in itself and "centre" not in itself
    # Bundle adjustment started at the true cameras comes back to the mapped model: it is the
    # least-squares optimum of its own tracks.
    back = [line for line in lines if "adjusted from the truth, against the mapped model" in line]
    assert len(back) == 2
    assert all(float(re.search(r"mean pair error ([0-9.]+) deg", line).group(1)) < 0.01 for line in back)
