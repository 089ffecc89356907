"""Synthetic training pairs: reproducibility, geometric consistency and ground-truth matches."""

from __future__ import annotations


import numpy as np
import pytest

import json

from impcli.datasets.cache import ConcatPairs, build_cache, load_cache
from impcli.cli.main import cli
from impcli.datasets.groundtruth import ground_truth_matches, interpolate_depth
from impcli.datasets.synthetic import CameraRange, SyntheticPair, TextureBank, generate_pair, rotation_angle


def data_synthetic(argv: list[str]):
    """`imp data synthetic ARGV`: the result, with .exit_code and .stderr."""
    from click.testing import CliRunner

    return CliRunner().invoke(cli, ["data", "synthetic", *argv], catch_exceptions=False)


@pytest.fixture(scope="module")
def pairs(texture_dir) -> list[SyntheticPair]:
    # One pair of each scene kind.
    return [generate_pair(11, texture_dir, kind=k) for k in ("room", "boxes", "floating")]


def _sampson(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    Fx0 = h0 @ F.T
    Ftx1 = h1 @ F
    num = np.sum(h1 * Fx0, axis=1)
    return np.abs(num) / np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)


def _features(image: np.ndarray, n: int = 1024):
    from impcli.features import get_extractor
    from impcli.io.images import load_image

    return get_extractor("rootsift", max_keypoints=n).extract(load_image(image, resize=None))


def test_same_seed_same_pair(texture_dir):
    a = generate_pair(5, texture_dir, size=(320, 240))
    b = generate_pair(5, texture_dir, size=(320, 240))
    assert a.image0.shape == (240, 320, 3) and a.image0.dtype == np.uint8
    assert np.array_equal(a.image0, b.image0) and np.array_equal(a.image1, b.image1)
    assert np.array_equal(a.depth0, b.depth0) and np.array_equal(a.depth1, b.depth1)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    c = generate_pair(6, texture_dir, size=(320, 240))
    assert not np.array_equal(a.image0, c.image0)


def test_pose_and_intrinsics_are_plausible(pairs):
    for p in pairs:
        assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(p.R), 1.0)
        angle = np.degrees(np.arccos(np.clip((np.trace(p.R) - 1) / 2, -1, 1)))
        assert angle <= 45.0 + 1e-6
        assert np.linalg.norm(p.t) > 0
        for K in (p.K0, p.K1):
            assert 0.7 * 640 - 1e-6 <= K[0, 0] <= 1.5 * 640 + 1e-6
        assert (p.depth0 > 0).mean() > 0.95 and (p.depth1 > 0).mean() > 0.95


def _reproject_pixels(p: SyntheticPair, step: int = 7):
    """Pixels of view 0 on smooth depth, their projections into view 1 and projected depths."""
    h, w = p.depth0.shape
    ys, xs = np.mgrid[3 : h - 3 : step, 3 : w - 3 : step]
    x0 = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    z0, ok0 = interpolate_depth(p.depth0, x0)
    x0, z0 = x0[ok0], z0[ok0]
    x1, z1 = _to_view1(p, x0, z0)
    z1_seen, ok1 = interpolate_depth(p.depth1, x1)
    keep = ok1 & (z1 > 0)
    return x0[keep], x1[keep], z1[keep], z1_seen[keep]


def _to_view1(p: SyntheticPair, x0: np.ndarray, z0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of view 0 at depths z0, projected by the true pose: view-1 pixels and depths."""
    X0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1) @ np.linalg.inv(p.K0).T * z0[:, None]
    X1 = X0 @ p.R.T + p.t
    proj = X1 @ p.K1.T
    return proj[:, :2] / proj[:, 2:3], X1[:, 2]


def test_depth_is_consistent_with_pose(pairs):
    for p in pairs:
        x0, x1, z1, seen = _reproject_pixels(p)
        rel = (seen - z1) / z1
        visible = np.abs(rel) < 0.01
        assert visible.mean() > 0.3, p.scene_kind
        # Anything not at the projected depth must be an occluder in front, never a surface
        # behind the point (that would mean the renderer or the pose is wrong).
        assert np.all(rel[~visible] < 0), p.scene_kind


def test_fundamental_matrix_of_rendered_correspondences(pairs):
    for p in pairs:
        x0, x1, z1, seen = _reproject_pixels(p)
        visible = np.abs(seen - z1) < 0.01 * z1
        err = _sampson(p.F, x0[visible], x1[visible])
        assert err.max() < 0.1, p.scene_kind
        # E and F agree with each other and have rank two.
        assert np.linalg.matrix_rank(p.F / np.abs(p.F).max(), tol=1e-8) == 2


def test_ground_truth_matches_on_sift(pairs):
    for p in pairs:
        f0, f1 = _features(p.image0), _features(p.image1)
        matches, un0, un1 = ground_truth_matches(f0.keypoints, f1.keypoints, p.depth0, p.depth1, p.K0, p.K1, p.R, p.t)
        assert matches.dtype.kind == "i" and matches.shape[1] == 2
        assert len(matches) >= 20, p.scene_kind
        assert len(np.unique(matches[:, 0])) == len(matches) and len(np.unique(matches[:, 1])) == len(matches)
        assert not un0[matches[:, 0]].any() and not un1[matches[:, 1]].any()
        assert un0.shape == (len(f0),) and un1.shape == (len(f1),)
        err = _sampson(p.F, f0.keypoints[matches[:, 0]].astype(np.float64), f1.keypoints[matches[:, 1]].astype(np.float64))
        assert err.mean() < 1.0, p.scene_kind
        assert (err < 3.0).mean() > 0.95, p.scene_kind
        # With real parallax and occlusion some keypoints surely have no counterpart.
        assert un0.sum() > 0 and un1.sum() > 0


def test_identity_pair_matches_itself(pairs):
    p = pairs[0]
    f = _features(p.image0)
    matches, un0, un1 = ground_truth_matches(f.keypoints, f.keypoints, p.depth0, p.depth0, p.K0, p.K0, np.eye(3), np.zeros(3))
    self_matches = matches[matches[:, 0] == matches[:, 1]]
    assert len(self_matches) == len(matches)
    assert len(self_matches) >= 0.85 * len(f)
    assert not un0.any() and not un1.any()


def test_ground_truth_handles_empty_and_out_of_view():
    depth = np.full((60, 80), 2.0, np.float32)
    K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
    m, u0, u1 = ground_truth_matches(np.zeros((0, 2)), np.array([[10.0, 10.0]]), depth, depth, K, K, np.eye(3), np.zeros(3))
    assert m.shape == (0, 2) and u0.shape == (0,) and u1.shape == (1,)
    # A shift of the camera by 10 m moves every point out of view: all unmatched.
    k = np.array([[20.0, 20.0], [40.0, 30.0]])
    m, u0, u1 = ground_truth_matches(k, k, depth, depth, K, K, np.eye(3), np.array([10.0, 0, 0]))
    assert len(m) == 0 and u0.all() and u1.all()


def test_cache_roundtrip_and_resume(tmp_path, texture_dir, capsys):
    out = tmp_path / "cache"
    paths = build_cache(out, 3, 3, max_keypoints=256, texture_dir=texture_dir, shard_size=2, progress=False)
    assert [q.name for q in paths] == ["shard_000000003_00002.npz", "shard_000000005_00001.npz"]
    stamp = [q.stat().st_mtime_ns for q in paths]
    build_cache(out, 3, 3, max_keypoints=256, texture_dir=texture_dir, shard_size=2, progress=False)
    assert [q.stat().st_mtime_ns for q in paths] == stamp  # resumed: nothing rebuilt
    with np.load(paths[0]) as z:
        assert z["descriptors0"].dtype == np.float16 and z["matches"].dtype == np.int16
        assert z["keypoints0"].dtype == np.float32 and z["offsets0"].shape == (3,)
    data = load_cache(out)
    assert len(data) == 3 and data.seeds == [3, 4, 5]
    item = data[1]
    n0, n1 = len(item["keypoints0"]), len(item["keypoints1"])
    assert 0 < n0 <= 256 and item["descriptors0"].shape == (n0, 128) and item["descriptors0"].dtype == np.float32
    assert item["unmatched1"].shape == (n1,) and item["K0"].shape == (3, 3) and item["t"].shape == (3,)
    if len(item["matches"]):
        assert item["matches"][:, 0].max() < n0 and item["matches"][:, 1].max() < n1
    with pytest.raises(ValueError):  # a different spec must not be mixed into the same folder
        build_cache(out, 3, 3, max_keypoints=512, texture_dir=texture_dir, shard_size=2, progress=False)


def test_cache_refresh_sees_new_shards(tmp_path, texture_dir):
    out = tmp_path / "growing"
    build_cache(out, 0, 1, max_keypoints=128, texture_dir=texture_dir, shard_size=1, progress=False)
    data = load_cache(out)
    assert len(data) == 1
    build_cache(out, 0, 2, max_keypoints=128, texture_dir=texture_dir, shard_size=1, progress=False)
    assert data.refresh() == 1 and len(data) == 2 and data.seeds == [0, 1]


def test_camera_range_bounds_the_rotation(texture_dir):
    narrow = CameraRange(baseline=(0.05, 0.2), max_rotation_deg=12.0)
    wide = CameraRange(baseline=(0.5, 1.1), max_rotation_deg=60.0)
    narrow_angles = [np.degrees(rotation_angle(generate_pair(s, texture_dir, cameras=narrow).R)) for s in range(3)]
    wide_angles = [np.degrees(rotation_angle(generate_pair(s, texture_dir, cameras=wide).R)) for s in range(3)]
    assert max(narrow_angles) <= 12.0
    assert max(wide_angles) <= 60.0 and np.mean(wide_angles) > np.mean(narrow_angles)
    # The default range draws exactly what it drew before the range was configurable.
    assert np.array_equal(generate_pair(5, texture_dir).image0, generate_pair(5, texture_dir, cameras=CameraRange()).image0)


def test_gaze_offset_moves_the_common_structure_across_the_image(texture_dir):
    # Both cameras aim at the same point: it sits on both principal points (unless a nearer
    # plane hides it from camera 0). A gaze offset aims the second camera elsewhere, so the
    # shared point, and the overlap with it, moves across view 1.
    size = (320, 240)

    def shifts(gaze_offset: float) -> list[float]:
        """Per seed: how far camera 0's looked-at point lands from view 1's principal point."""
        out = []
        for seed in range(4):
            p = generate_pair(seed, texture_dir, size=size, kind="floating",
                              cameras=CameraRange(gaze_offset=gaze_offset))
            centre = p.K0[:2, 2][None]
            x1, _ = _to_view1(p, centre, interpolate_depth(p.depth0, centre)[0])
            out.append(float(np.linalg.norm(x1[0] - p.K1[:2, 2])))
        return out

    shift_same, shift_moved = shifts(0.0), shifts(0.5)
    assert sum(d < 1.0 for d in shift_same) >= 2
    assert not any(d < 1.0 for d in shift_moved) and np.median(shift_moved) > 0.1 * size[0]


@pytest.mark.parametrize("bad", [{"baseline": (0.0, 0.5)}, {"baseline": (0.8, 0.4)}, {"max_rotation_deg": 0.0},
                                 {"gaze_offset": -0.1}, {"gaze_offset": 1.5}])
def test_camera_range_rejects_nonsense(bad):
    with pytest.raises(ValueError):
        CameraRange(**bad)


def test_cache_records_its_camera_range_and_keeps_them_apart(tmp_path, texture_dir):
    wide = CameraRange(baseline=(0.4, 1.0), max_rotation_deg=60.0)
    build_cache(tmp_path / "wide", 0, 1, max_keypoints=128, texture_dir=texture_dir, progress=False, cameras=wide)
    meta = json.loads((tmp_path / "wide" / "cache.json").read_text())
    assert meta["baseline"] == [0.4, 1.0] and meta["max_rotation_deg"] == 60.0
    with pytest.raises(ValueError):  # default cameras into a wide-baseline folder
        build_cache(tmp_path / "wide", 0, 2, max_keypoints=128, texture_dir=texture_dir, progress=False)
    build_cache(tmp_path / "default", 0, 1, max_keypoints=128, texture_dir=texture_dir, progress=False)
    assert "baseline" not in json.loads((tmp_path / "default" / "cache.json").read_text())
    assert "gaze_offset" not in meta  # caches built before the offset was configurable still match
    made = data_synthetic([str(tmp_path / "shifted"), "--start", "0", "--num", "1", "--max-keypoints", "128",
                           "--textures", str(texture_dir), "--baseline", "0.4", "1.0", "--max-rotation", "60",
                           "--gaze-offset", "0.4"])
    assert made.exit_code == 0, made.output
    assert json.loads((tmp_path / "shifted" / "cache.json").read_text())["gaze_offset"] == 0.4
    with pytest.raises(ValueError):  # same baselines, other gaze offset
        build_cache(tmp_path / "shifted", 0, 2, max_keypoints=128, texture_dir=texture_dir, progress=False, cameras=wide)
    bad = data_synthetic([str(tmp_path / "bad"), "--gaze-offset", "-1", "--procedural-textures"])
    assert bad.exit_code == 1 and bad.stderr.startswith("Error: ") and bad.stderr.count("\n") == 1, bad.stderr


def test_concatenated_caches_read_as_one(tmp_path, texture_dir):
    build_cache(tmp_path / "a", 0, 2, max_keypoints=128, texture_dir=texture_dir, shard_size=1, progress=False)
    build_cache(tmp_path / "b", 7, 1, max_keypoints=128, texture_dir=texture_dir, progress=False)
    both = ConcatPairs([load_cache(tmp_path / "a"), load_cache(tmp_path / "b")])
    assert len(both) == 3
    assert [int(both[i]["seed"]) for i in range(3)] == [0, 1, 7] and int(both[-1]["seed"]) == 7
    with pytest.raises(IndexError):
        both[3]


def test_repeated_pattern_is_a_grid_of_copies(texture_dir):
    tex = TextureBank(texture_dir).repeated_crop(np.random.default_rng(3))
    h, w = tex.shape[:2]
    assert tex.dtype == np.float32 and 0.0 <= tex.min() and tex.max() <= 1.0
    # Shifted by one cell (w / columns) the pattern nearly matches itself; by half a cell it does not.
    def shifted(s: int) -> float:
        return float(np.abs(tex - np.roll(tex, s, axis=1)).mean())

    typical = float(np.median([shifted(s) for s in range(8, w - 8)]))
    cell = min((w // n for n in range(3, 9) if w % n == 0), key=shifted)
    assert shifted(cell) < 0.6 * typical
    assert shifted(cell + cell // 2) > 0.8 * typical


def _nearest_other_descriptor(image: np.ndarray) -> float:
    d = _features(image, 512).descriptors
    dist = np.linalg.norm(d[:, None] - d[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    return float(np.median(dist.min(axis=1)))


def test_repeated_surfaces_make_descriptors_ambiguous(texture_dir):
    # What the option is for: many keypoints have a near-copy elsewhere in the same view.
    plain = TextureBank(texture_dir)
    repeated = TextureBank(texture_dir, repeated=1.0)
    for seed in (1, 2):
        a = generate_pair(seed, plain, kind="room").image0
        b = generate_pair(seed, repeated, kind="room").image0
        assert _nearest_other_descriptor(b) < 0.8 * _nearest_other_descriptor(a)


def test_repeated_off_draws_what_it_drew_before(texture_dir):
    default = generate_pair(4, texture_dir)
    assert np.array_equal(default.image0, generate_pair(4, TextureBank(texture_dir, repeated=0.0)).image0)
    assert not np.array_equal(default.image0, generate_pair(4, TextureBank(texture_dir, repeated=1.0)).image0)
    with pytest.raises(ValueError):
        TextureBank(texture_dir, repeated=1.5)


def test_cache_records_repeated_surfaces_and_keeps_them_apart(tmp_path, texture_dir):
    build_cache(tmp_path / "rep", 0, 1, max_keypoints=128, texture_dir=texture_dir, progress=False, repeated=0.5)
    assert json.loads((tmp_path / "rep" / "cache.json").read_text())["repeated"] == 0.5
    with pytest.raises(ValueError):  # plain surfaces into a repeated-pattern folder
        build_cache(tmp_path / "rep", 0, 2, max_keypoints=128, texture_dir=texture_dir, progress=False)
    with pytest.raises(ValueError):
        build_cache(tmp_path / "bad", 0, 1, max_keypoints=128, texture_dir=texture_dir, progress=False, repeated=-0.1)
    assert not (tmp_path / "bad").exists()
    bad = data_synthetic([str(tmp_path / "bad"), "--repeated", "2", "--procedural-textures"])
    assert bad.exit_code == 2 and "--repeated" in bad.stderr  # click's usage error names the option


def test_without_a_texture_folder_the_pairs_are_procedural(tmp_path):
    # No photographs anywhere: procedural stand-ins give a textured, reproducible pair.
    bank = TextureBank(None)
    assert bank.procedural and bank.files == []
    a, b = generate_pair(2, None, size=(320, 240)), generate_pair(2, bank, size=(320, 240))
    assert np.array_equal(a.image0, b.image0)
    assert a.image0.std() > 10 and (a.depth0 > 0).mean() > 0.9
    build_cache(tmp_path / "proc", 2, 1, max_keypoints=128, progress=False)
    assert json.loads((tmp_path / "proc" / "cache.json").read_text())["texture_dir"] is None
    assert len(load_cache(tmp_path / "proc")) == 1


def test_the_command_asks_for_textures_by_name(tmp_path, texture_dir):
    none = data_synthetic([str(tmp_path / "a"), "--num", "1"])
    assert none.exit_code == 1 and "--textures DIR" in none.stderr and "--procedural-textures" in none.stderr
    both = data_synthetic([str(tmp_path / "a"), "--num", "1", "--textures", str(texture_dir), "--procedural-textures"])
    assert both.exit_code == 1 and "not both" in both.stderr
    assert not (tmp_path / "a").exists()


def test_the_commands_camera_defaults_are_the_libraries():
    from impcli.cli import data

    default = CameraRange()
    assert (data.BASELINE, data.MAX_ROTATION_DEG, data.GAZE_OFFSET) == (default.baseline, default.max_rotation_deg,
                                                                       default.gaze_offset)


def test_a_cache_worker_process_runs_one_torch_and_one_opencv_thread(monkeypatch) -> None:
    # The parallelism of `imp data synthetic --workers N` is across processes; a learned
    # extractor with torch's own threads in every worker oversubscribes the cores.
    import cv2
    import torch

    from impcli.datasets import cache

    seen = {}
    monkeypatch.setattr(cache, "build_shard", lambda *args: seen.update(torch=torch.get_num_threads(),
                                                                       cv2=cv2.getNumThreads()) or {})
    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        cache._build_shard_task(())
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
    assert seen == {"torch": 1, "cv2": 1}
