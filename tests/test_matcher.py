"""The test-time procedure: early stop, pose-guided matching, EIMP index maps, degenerate input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from impcli import ImpError, Matcher
from impcli.features.base import Features
from impcli.geometry.epipolar import sampson_distance
from impcli.models.imp import IMP, IMPConfig
from impcli.models.sinkhorn import log_optimal_transport
from impcli.pipeline.iterative import pose_guided_matches
from impcli.pipeline.options import MatcherOptions

DATA = Path(__file__).parent / "data"
# A mild homography: the "easy pair" of an image and a slightly warped copy.
H_MILD = np.array([[0.97, 0.03, 12.0], [-0.02, 0.98, 8.0], [2e-5, 1e-5, 1.0]])


def untrained(num_blocks: int = 6) -> IMP:
    """Zero residuals: every block assigns like a sharp descriptor matcher (deterministic)."""
    return IMP(IMPConfig(num_blocks=num_blocks))


@pytest.fixture(scope="module")
def image0() -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(DATA / "herzjesu_0.jpg")), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def warped(image0) -> np.ndarray:
    h, w = image0.shape[:2]
    return cv2.warpPerspective(image0, H_MILD, (w, h))


def test_early_stop_triggers_on_an_easy_pair_not_before_block_three(image0, warped) -> None:
    m = Matcher(model=untrained(6), max_keypoints=512, resize=640)
    r = m.match(image0, warped)
    blocks = r.blocks
    assert 3 <= r.blocks_run < 6
    assert blocks[-1].pose_change_deg is not None and blocks[-1].pose_change_deg < 1.5
    # Poses are estimated from the third block on, never before.
    assert all(it.inliers is None for it in blocks[:2])
    assert r.F is not None and r.num_inliers > 50

    full = Matcher(model=untrained(6), max_keypoints=512, resize=640, early_stop=False).match(image0, warped)
    assert full.blocks_run == 6


def test_early_stop_waits_for_a_pose_with_enough_inliers(image0, warped) -> None:
    opts = {"model": untrained(6), "max_keypoints": 512, "resize": 640}
    stopped = Matcher(**opts).match(image0, warped)
    blocks = stopped.blocks
    assert len(blocks) < 6
    # The same pair, the same converging poses, but none has this many inliers: no stop.
    needed = max(it.inliers or 0 for it in blocks) + 1
    full = Matcher(min_stop_inliers=needed, **opts).match(image0, warped)
    assert full.blocks_run == 6


def _scripted(monkeypatch, inliers: list[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Make the loop's block estimates have these inlier counts and a distinct F each.

    Returns (the F of each estimate, the F list pose-guided matching is called with)."""
    from impcli.pipeline import iterative
    from impcli.pipeline.geometry import PoseEstimate
    from impcli.robust import TwoViewGeometry

    Fs = [np.diag([1.0, 1.0, float(i + 2)]) for i in range(len(inliers))]
    calls = iter(range(len(inliers)))

    def estimate(self, pairs, keep0, keep1, ransac_px, confidence):
        i = next(calls)
        mask = np.zeros(max(inliers) + 5, bool)
        mask[: inliers[i]] = True
        # R changes by 10 deg each block: never converged.
        R = cv2.Rodrigues(np.array([0.0, np.deg2rad(10.0 * i), 0.0]))[0]
        return PoseEstimate(TwoViewGeometry(mask, F=Fs[i]), R, np.array([1.0, 0, 0]), from_prior=False)

    seen: list[np.ndarray] = []
    real = iterative.pose_guided_matches

    def guided(log_p, k0, k1, F, *args, **kwargs):
        seen.append(F)
        return real(log_p, k0, k1, F, *args, **kwargs)

    monkeypatch.setattr(iterative._Images, "estimate", estimate)
    monkeypatch.setattr(iterative, "pose_guided_matches", guided)
    return Fs, seen


@pytest.mark.parametrize("guide_with, expected", [("last", 3), ("most_inliers", 1)])
def test_pose_guided_matching_gates_with_the_chosen_block_estimate(monkeypatch, image0, warped, guide_with,
                                                                    expected) -> None:
    # Blocks 3..6 estimate poses with 20, 60, 35 and 25 inliers.
    Fs, seen = _scripted(monkeypatch, [20, 60, 35, 25])
    r = Matcher(model=untrained(6), max_keypoints=256, resize=640, guide_with=guide_with).match(image0, warped)
    assert len(seen) == 1 and np.array_equal(seen[0], Fs[expected])
    assert r.pose_guided and r.iterations[-1].gated_by_block == expected + 3


def test_matches_follow_the_true_homography(image0, warped) -> None:
    r = Matcher(model=untrained(4), max_keypoints=512, resize=640).match(image0, warped)
    x0 = r.keypoints0[r.matches[:, 0]]
    x1 = r.keypoints1[r.matches[:, 1]]
    proj = cv2.perspectiveTransform(x0.reshape(-1, 1, 2).astype(np.float64), H_MILD).reshape(-1, 2)
    err = np.linalg.norm(proj - x1, axis=1)
    assert np.mean(err[r.inliers] < 3.0) > 0.9


def test_pose_guided_matching_only_returns_matches_inside_the_band() -> None:
    rng = np.random.default_rng(0)
    kpts0 = torch.from_numpy(rng.uniform(0, 640, (300, 2)))
    kpts1 = torch.from_numpy(rng.uniform(0, 640, (280, 2)))
    log_p = log_optimal_transport(torch.randn(1, 300, 280, dtype=torch.float64) * 4, torch.tensor(1.0), 10)
    F = np.array([[0.0, -1e-3, 0.1], [1e-3, 0.0, -0.3], [-0.1, 0.3, 1.0]])
    for threshold in (2.0, 8.0):
        matches0, scores0 = pose_guided_matches(log_p, kpts0, kpts1, F, threshold, match_threshold=0.01)
        idx0 = torch.nonzero(matches0[0] >= 0).squeeze(1).numpy()
        idx1 = matches0[0, idx0].numpy()
        assert len(idx0) > 0
        d = sampson_distance(F, kpts0.numpy()[idx0], kpts1.numpy()[idx1])
        assert np.all(d <= threshold**2 + 1e-9)
        assert np.all(scores0[0, idx0].numpy() > 0.01)


def with_dustbin(model: IMP, score: float) -> IMP:
    # Between the logits of true (cos ~0.9) and false (cos ~0.7) descriptor pairs, so that
    # unmatched keypoints go to the dustbin as a trained model's do.
    for head in model.assignments:
        head.dustbin.data.fill_(score)
    return model


def test_eimp_prunes_for_real_and_returns_original_indices(image0) -> None:
    # A crop: most keypoints of image 0 have no partner, so pooling has something to remove.
    h, w = image0.shape[:2]
    crop = np.ascontiguousarray(image0[: h // 2, : w // 2])
    opts = dict(max_keypoints=1024, resize=None, early_stop=False, first_pose_block=1)
    imp = Matcher(model=with_dustbin(untrained(4), 45.0), mode="imp", **opts).match(image0, crop)
    eimp = Matcher(model=with_dustbin(untrained(4), 45.0), mode="eimp", min_pool_keypoints=64, **opts).match(
        image0, crop
    )
    blocks = eimp.blocks
    assert blocks[-1].keypoints0 < blocks[0].keypoints0  # fewer keypoints in later blocks
    assert np.array_equal(imp.keypoints0, eimp.keypoints0) and np.array_equal(imp.keypoints1, eimp.keypoints1)
    # The crop is an identity transform: an inlier must join the same location in both images
    # (with indices into the pruned sets, the matches would join unrelated keypoints).
    inl = eimp.matches[eimp.inliers]
    d = np.linalg.norm(eimp.keypoints0[inl[:, 0]] - eimp.keypoints1[inl[:, 1]], axis=1)
    assert len(d) > 30 and np.mean(d < 1.0) > 0.95


def test_eimp_leaves_sets_at_the_floor_whole(image0) -> None:
    # A third of the image: a few hundred keypoints against image 0's 1024.
    h, w = image0.shape[:2]
    crop = np.ascontiguousarray(image0[: h // 3, : w // 3])
    opts = {"max_keypoints": 1024, "resize": None, "early_stop": False, "first_pose_block": 1, "mode": "eimp"}

    def kept(**extra) -> list[tuple[int, int]]:
        r = Matcher(model=with_dustbin(untrained(4), 45.0), **opts, **extra).match(image0, crop)
        return [(it.keypoints0, it.keypoints1) for it in r.blocks]

    floor = MatcherOptions().min_pool_keypoints
    default = kept()
    n0, n1 = default[0]
    assert n1 <= floor < n0
    assert all(k1 == n1 for _, k1 in default)  # the small set is never pruned
    assert default[-1][0] < n0  # the large one is
    assert kept(min_pool_keypoints=64)[-1][1] < n1  # with a lower floor the small set is pruned too


def test_eimp_is_imp_when_no_set_is_above_the_floor(image0, warped) -> None:
    # Pooling could not remove anything, so EIMP must not pay for it, nor differ from IMP.
    opts = {"max_keypoints": 300, "resize": None}
    imp = Matcher(model=with_dustbin(untrained(4), 45.0), mode="imp", **opts).match(image0, warped)
    eimp = Matcher(model=with_dustbin(untrained(4), 45.0), mode="eimp", min_pool_keypoints=300, **opts).match(
        image0, warped
    )
    assert np.array_equal(imp.matches, eimp.matches) and np.array_equal(imp.inliers, eimp.inliers)

    def steps(r) -> list[dict]:
        return [{k: v for k, v in it.to_dict().items() if k != "time_s"} for it in r.iterations]

    assert steps(imp) == steps(eimp)  # same blocks, and no matching before the first pose block
    assert "matches" not in steps(eimp)[0]


def features(xy: np.ndarray, size=(640, 480), seed: int = 0) -> Features:
    rng = np.random.default_rng(seed)
    desc = rng.random((len(xy), 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-9)
    return Features(xy.astype(np.float32), np.ones(len(xy), np.float32), desc, size)


@pytest.mark.parametrize("n", [0, 1, 5, 7])
def test_too_few_keypoints_give_no_geometry_and_no_exception(n: int) -> None:
    xy = np.random.default_rng(n).uniform(0, 400, (n, 2))
    f = features(xy)
    r = Matcher(model=untrained(3)).match_features(f, f)
    assert r.F is None and r.E is None
    assert len(r.matches) <= n
    assert any(flag.startswith("no_geometry") or flag == "few_keypoints" for flag in r.flags)
    json.dumps(r.to_dict())


def test_collinear_points_give_no_geometry() -> None:
    s = np.linspace(0, 400, 60)
    xy = np.stack([s, 0.5 * s + 10], 1)
    f = features(xy)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    r = Matcher(model=untrained(3)).match_features(f, f, K, K)
    assert len(r.matches) > 8  # identical descriptors do match ...
    assert r.F is None and r.R is None  # ... but collinear points fix no geometry
    assert not r.inliers.any()


def test_intrinsics_give_essential_matrix_and_pose(image0, warped) -> None:
    K = np.array([[600.0, 0, 320], [0, 600, 213], [0, 0, 1]])
    m = Matcher(model=untrained(3), max_keypoints=512, resize=640)
    with_k = m.match(image0, warped, K, K)
    assert with_k.E is not None and with_k.R is not None and with_k.t is not None
    assert with_k.E.shape == (3, 3) and abs(np.linalg.norm(with_k.t) - 1) < 1e-6
    without = m.match(image0, warped)
    assert without.F is not None and without.E is None and without.R is None
    assert "early_stop_used_pinhole_prior" in without.flags
    d = without.to_dict()
    assert d["E"] is None and len(d["matches"]) == without.num_matches
    json.dumps(d)
    with pytest.raises(ImpError):
        m.match_features(m.extract(image0), m.extract(warped), K, None)
    with pytest.raises(ImpError):
        m.match(image0, warped, np.eye(2), np.eye(2))


def test_options_are_validated() -> None:
    with pytest.raises(ImpError, match="mode"):
        Matcher(model=untrained(2), mode="fast")
    with pytest.raises(ImpError, match="features"):
        Matcher(model=untrained(2), features="superpoint")
    with pytest.raises(ImpError, match="guide_with"):
        Matcher(model=untrained(2), guide_with="first")
    with pytest.raises(ImpError, match="min_stop_inliers"):
        Matcher(model=untrained(2), min_stop_inliers=-1)
    with pytest.raises(ImpError, match="min_pool_keypoints"):
        Matcher(model=untrained(2), min_pool_keypoints=-1)
    with pytest.raises(ImpError, match="pool_candidates"):
        Matcher(model=untrained(2), pool_candidates="attention")
    # A misspelt option is an ImpError that names it, not a TypeError from the dataclass.
    with pytest.raises(ImpError, match="unknown matcher option erly_stop"):
        Matcher(model=untrained(2), erly_stop=False)


def test_both_images_extracted_side_by_side_give_the_same_features(image0, warped) -> None:
    matcher = Matcher(model=untrained(), max_keypoints=512, threads=2)
    assert matcher.extractor.images_in_parallel
    pair = matcher.extract_pair(image0, warped)
    assert cv2.getNumThreads() == 2  # OpenCV's thread count is given back
    for got, want in zip(pair, (matcher.extract(image0), matcher.extract(warped))):
        assert np.array_equal(got.keypoints, want.keypoints)
        assert np.array_equal(got.descriptors, want.descriptors)
    with pytest.raises(ImpError, match="not found"):  # an error in either thread reaches the caller
        matcher.extract_pair(image0, "/nonexistent/image.jpg")
    assert cv2.getNumThreads() == 2


def test_the_matcher_loads_colour_for_an_extractor_that_reads_it(image0) -> None:
    seen = []

    class Recorder:
        name, descriptor_dim = "rootsift", 128

        def __init__(self, colour: bool) -> None:
            self.colour = colour

        def extract(self, image):
            seen.append(image.rgb)
            return features(np.random.default_rng(0).uniform(0, 300, (20, 2)))

    grey = cv2.cvtColor(image0, cv2.COLOR_RGB2GRAY)
    m = Matcher(model=untrained(2), resize=640)
    m.extractor = Recorder(colour=False)
    m.extract(image0)
    m.extractor = Recorder(colour=True)
    m.extract(image0)
    m.extract(grey)
    assert seen[0] is None, "RootSIFT and SuperPoint are given grey only"
    assert seen[1] is not None and seen[1].shape == (*image0.shape[:2], 3)
    assert seen[2] is None, "a grey image has no colour to give"
