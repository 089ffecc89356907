"""Real-data training caches (MegaDepth-style): scene folders, scene_info files, ground truth."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from PIL import Image

from impcli import ImpError
from impcli.datasets.cache import build_cache, load_cache
from impcli.datasets.scenes import build_scene_cache, load_depth, read_scene_folder, read_scene_info
from impcli.datasets.synthetic import generate_pair


def _camera_line(name, K, R, t) -> str:
    return " ".join([name, *(f"{v:.17g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *R.ravel(), *t))])


@pytest.fixture(scope="module")
def scene(tmp_path_factory, texture_dir):
    """One synthetic pair written out as a scene folder: camera 0 at the world origin."""
    root = tmp_path_factory.mktemp("scene")
    (root / "images").mkdir()
    (root / "depths").mkdir()
    pair = generate_pair(3, texture_dir)
    Image.fromarray(pair.image0).save(root / "images" / "a.png")
    Image.fromarray(pair.image1).save(root / "images" / "b.png")
    np.save(root / "depths" / "a.npy", pair.depth0)
    with h5py.File(root / "depths" / "b.h5", "w") as f:
        f["depth"] = pair.depth1
    (root / "cameras.txt").write_text(
        "# name fx fy cx cy R t\n"
        + _camera_line("a.png", pair.K0, np.eye(3), np.zeros(3)) + "\n"
        + _camera_line("b.png", pair.K1, pair.R, pair.t) + "\n"
    )
    (root / "pairs.txt").write_text("a.png b.png\n")
    return root, pair


def test_scene_folder_gives_the_pose_and_the_ground_truth_of_the_synthetic_cache(scene, tmp_path, texture_dir):
    root, pair = scene
    pairs = read_scene_folder(root)
    assert len(pairs) == 1
    R, t = pairs[0].relative_pose()
    assert np.allclose(R, pair.R) and np.allclose(t, pair.t)

    build_scene_cache(tmp_path / "real", pairs, max_keypoints=256, resize=None, progress=False)
    build_cache(tmp_path / "synthetic", 3, 1, max_keypoints=256, texture_dir=texture_dir, progress=False)
    real, synthetic = load_cache(tmp_path / "real")[0], load_cache(tmp_path / "synthetic")[0]
    assert len(real["matches"]) > 20
    for key in ("keypoints0", "keypoints1", "matches", "unmatched0", "unmatched1", "K0", "K1"):
        assert np.array_equal(real[key], synthetic[key]), key

    # RootSIFT ignores a detection threshold: the same features, and none recorded in the cache.
    build_scene_cache(tmp_path / "sift", pairs, max_keypoints=256, resize=None, progress=False, detection_threshold=0.0)
    assert np.array_equal(load_cache(tmp_path / "sift")[0]["keypoints0"], real["keypoints0"])
    assert "detection_threshold" not in (tmp_path / "sift" / "cache.json").read_text()


def test_depth_of_another_size_is_resized_and_bad_depth_is_an_error(tmp_path):
    depth = np.arange(12, dtype=np.float32).reshape(3, 4) + 1
    np.save(tmp_path / "d.npy", depth)
    big = load_depth(tmp_path / "d.npy", (8, 6))
    assert big.shape == (6, 8) and set(np.unique(big)) <= set(np.unique(depth))
    np.save(tmp_path / "bad.npy", np.zeros((2, 2, 2), np.float32))
    with pytest.raises(ImpError, match="expected"):
        load_depth(tmp_path / "bad.npy", (2, 2))
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(ImpError, match="cannot read depth"):
        load_depth(tmp_path / "junk.h5", (2, 2))


def test_scene_folder_errors_name_the_problem(scene, tmp_path):
    root, _ = scene
    (tmp_path / "images").mkdir()
    (tmp_path / "depths").mkdir()
    (tmp_path / "cameras.txt").write_text("a.png 1 2 3\n")
    with pytest.raises(ImpError, match="line 1: expected a name and 16 numbers"):
        read_scene_folder(tmp_path)
    (tmp_path / "cameras.txt").write_text((root / "cameras.txt").read_text())
    with pytest.raises(ImpError, match="no depth map for a.png"):
        read_scene_folder(tmp_path)
    for name in ("a.npy", "b.h5"):
        (tmp_path / "depths" / name).write_bytes((root / "depths" / name).read_bytes())
    with pytest.raises(ImpError, match="missing pairs.txt"):
        read_scene_folder(tmp_path)
    (tmp_path / "pairs.txt").write_text("a.png c.png\n")
    with pytest.raises(ImpError, match="line 1: no camera for c.png"):
        read_scene_folder(tmp_path)


def test_a_broken_pair_is_skipped_and_the_rest_is_kept(scene, tmp_path, capsys):
    root, _ = scene
    good = read_scene_folder(root)[0]
    broken = type(good)("scene/broken", good.view0, type(good.view1)(root / "images" / "missing.png", good.view1.depth,
                                                                      good.view1.K, good.view1.R, good.view1.t))
    build_scene_cache(tmp_path / "c", [broken, good], max_keypoints=128, resize=None, progress=False)
    assert len(load_cache(tmp_path / "c")) == 1
    assert "skipped scene/broken" in capsys.readouterr().err


def test_megadepth_scene_info_pairs_are_filtered_by_overlap(tmp_path):
    poses = np.stack([np.eye(4)] * 3)
    poses[1, :3, 3] = [1.0, 0, 0]
    info = {
        "image_paths": np.array(["Undistorted_SfM/0001/images/a.jpg", "Undistorted_SfM/0001/images/b.jpg",
                                 "Undistorted_SfM/0001/images/c.jpg"], dtype=object),
        "depth_paths": np.array(["phoenix/0001/depths/a.h5", "phoenix/0001/depths/b.h5",
                                 "phoenix/0001/depths/c.h5"], dtype=object),
        "intrinsics": np.stack([np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])] * 3),
        "poses": poses,
        "pair_infos": np.array([((0, 1), 0.5, None), ((0, 2), 0.05, None), ((1, 2), 0.9, None)], dtype=object),
    }
    np.savez(tmp_path / "0001.npz", **info)
    pairs = read_scene_info(tmp_path / "0001.npz", "/data/megadepth")
    assert [p.name for p in pairs] == ["0001/0-1"]
    assert str(pairs[0].view1.image) == "/data/megadepth/Undistorted_SfM/0001/images/b.jpg"
    R, t = pairs[0].relative_pose()
    assert np.allclose(R, np.eye(3)) and np.allclose(t, [1.0, 0, 0])

    del info["pair_infos"]
    info["overlap_matrix"] = np.array([[1.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 1.0]])
    np.savez(tmp_path / "0002.npz", **info)
    assert [p.name for p in read_scene_info(tmp_path / "0002.npz", tmp_path)] == ["0002/0-1", "0002/1-2"]

    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ImpError, match="cannot read scene info"):
        read_scene_info(tmp_path / "bad.npz", tmp_path)


def test_scene_cache_command(scene, tmp_path):
    from click.testing import CliRunner

    from impcli.cli.main import cli

    root, _ = scene
    ok = CliRunner().invoke(cli, ["data", "scenes", str(root), str(tmp_path / "out"), "--max-keypoints", "128",
                                  "--resize", "0"], catch_exceptions=False)
    assert ok.exit_code == 0, ok.output
    assert len(load_cache(tmp_path / "out")) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(cli, ["data", "scenes", str(empty), str(tmp_path / "out2")], catch_exceptions=False)
    assert bad.exit_code == 1 and bad.stderr.startswith("Error: ") and bad.stderr.count("\n") == 1, bad.stderr
