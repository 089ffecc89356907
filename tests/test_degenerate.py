"""One geometry entry point (E falls back to F) and degenerate configurations flagged (issue 19.5, 20.3)."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from conftest import FAST_OPTIONS
from impcli.cli.main import cli
from impcli.geometry.epipolar import fundamental_from_essential, normalize_F
from impcli.pipeline.geometry import estimate_pose, without_degeneracy
from impcli.robust import ESTIMATOR_FAILED
from impcli.robust import opencv as backend
from impcli.robust.degeneracy import HOMOGRAPHY, PLANAR, PURE_ROTATION, RANK_ONE_F, ZERO_BASELINE

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
THRESHOLD = 1.0


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(degrees))[0]


def project(X: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    x = (X @ R.T + t) @ K.T
    return x[:, :2] / x[:, 2:]


def scene(R: np.ndarray, t, planar: bool = False, n: int = 300, noise: float = 0.2, seed: int = 0):
    """Matched pixels of random points (depth 4..10, or all on one tilted plane) seen from two cameras."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([-1.0, -0.75], [1.0, 0.75], (n, 2))
    depth = 6.0 + 0.8 * xy[:, 0] if planar else rng.uniform(4.0, 10.0, n)
    X = np.c_[xy * depth[:, None], depth]
    x0 = project(X, np.eye(3), np.zeros(3)) + rng.normal(0, noise, (n, 2))
    x1 = project(X, R, np.asarray(t, float)) + rng.normal(0, noise, (n, 2))
    return x0, x1


def final(x0, x1, calibrated: bool):
    Ks = (K, K) if calibrated else (None, None)
    pose = estimate_pose(x0, x1, SIZE, SIZE, *Ks, THRESHOLD, 0.9999)
    return without_degeneracy(pose.geometry, x0, x1, THRESHOLD, *Ks)


# --- the one entry point ------------------------------------------------------------------------


def test_estimate_pose_with_and_without_intrinsics():
    x0, x1 = scene(rotation([0.3, 1, 0.1], 10), [-1.0, 0.1, 0.2])
    uncalibrated = estimate_pose(x0, x1, SIZE, SIZE, None, None, THRESHOLD, 0.9999)
    assert uncalibrated.from_prior and uncalibrated.geometry.E is None and uncalibrated.R is not None
    calibrated = estimate_pose(x0, x1, SIZE, SIZE, K, K, THRESHOLD, 0.9999).geometry
    assert calibrated.flag is None and calibrated.has_pose
    # One model: F and the mask come from the essential estimate.
    np.testing.assert_allclose(calibrated.F, normalize_F(fundamental_from_essential(calibrated.E, K, K)))
    with pytest.raises(ValueError):
        estimate_pose(x0, x1, SIZE, SIZE, K, None, THRESHOLD, 0.9999)


def test_a_calibrated_pair_whose_E_fails_still_gets_F(monkeypatch):
    x0, x1 = scene(rotation([0.3, 1, 0.1], 10), [-1.0, 0.1, 0.2], seed=3)

    def broken(*args, **kwargs):
        raise cv2.error("simulated")

    monkeypatch.setattr(backend.cv2, "findEssentialMat", broken)
    pose = estimate_pose(x0, x1, SIZE, SIZE, K, K, THRESHOLD, 0.9999)
    assert pose.geometry.F is not None and pose.geometry.E is None and pose.R is None
    assert pose.geometry.flag == f"essential_{ESTIMATOR_FAILED}"
    # The loop between blocks keeps to E (its estimates must carry a pose).
    assert estimate_pose(x0, x1, SIZE, SIZE, K, K, THRESHOLD, 0.9999, fall_back_to_F=False).geometry.F is None


# --- degenerate configurations, synthetic -------------------------------------------------------


def test_a_real_baseline_is_not_degenerate():
    x0, x1 = scene(rotation([0.3, 1, 0.1], 10), [-1.0, 0.1, 0.2])
    for calibrated in (False, True):
        geometry, degeneracy = final(x0, x1, calibrated)
        assert degeneracy is None and geometry.F is not None


def test_zero_displacement_drops_F_and_the_pose():
    x0, _ = scene(np.eye(3), [1.0, 0, 0])
    x1 = x0 + np.random.default_rng(1).normal(0, 0.1, x0.shape)
    for calibrated in (False, True):
        geometry, degeneracy = final(x0, x1, calibrated)
        assert degeneracy is not None and degeneracy.flag == ZERO_BASELINE, calibrated
        assert geometry.F is None and geometry.E is None and geometry.t is None
        assert geometry.num_inliers > 250  # the matches still agree: the mask stays


def test_pure_rotation_keeps_R_and_drops_t_with_intrinsics_and_F_without():
    R = rotation([0.2, 1.0, 0.0], 12)
    x0, x1 = scene(R, [0.0, 0.0, 0.0], seed=2)
    geometry, degeneracy = final(x0, x1, calibrated=True)
    assert degeneracy is not None and degeneracy.flag == PURE_ROTATION, degeneracy
    assert geometry.t is None and geometry.E is None and geometry.F is None
    assert geometry.R is not None and np.degrees(np.arccos((np.trace(geometry.R.T @ R) - 1) / 2)) < 0.5
    geometry, degeneracy = final(x0, x1, calibrated=False)
    # Pixels alone cannot tell a rotation from a plane: flagged; F goes only when it is rank 1.
    assert degeneracy is not None and degeneracy.flag in (HOMOGRAPHY, RANK_ONE_F)
    assert (geometry.F is None) == (degeneracy.flag == RANK_ONE_F)


def test_a_planar_scene_with_intrinsics_is_flagged_but_kept():
    x0, x1 = scene(rotation([0, 1, 0], 8), [-1.0, 0.0, 0.1], planar=True, seed=4)
    geometry, degeneracy = final(x0, x1, calibrated=True)
    assert degeneracy is not None and degeneracy.flag == PLANAR and degeneracy.drops == ()
    assert geometry.R is not None and geometry.t is not None and geometry.F is not None
    geometry, degeneracy = final(x0, x1, calibrated=False)
    assert degeneracy is not None and degeneracy.flag == HOMOGRAPHY and geometry.F is not None


# --- the command, on the example image ----------------------------------------------------------


def match_json(a, b, tmp_path, *extra):
    out = tmp_path / "r.json"
    result = CliRunner().invoke(cli, ["match", str(a), str(b), "--out", str(out), *FAST_OPTIONS, *extra],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output, json.loads(out.read_text())


@pytest.mark.parametrize("focal", [None, "500"])
def test_imp_match_of_an_image_with_its_copy_says_zero_baseline(herzjesu, tmp_path, focal):
    copy = tmp_path / "copy.jpg"
    shutil.copy(herzjesu[0], copy)
    summary, data = match_json(herzjesu[0], copy, tmp_path, *(["--focal", focal] if focal else []))
    flag = f"degenerate:{ZERO_BASELINE}"
    assert flag in data["flags"] and "no_geometry:too_few_inliers" not in data["flags"]
    assert data["F"] is None and data["t"] is None
    assert "barely move" in data["reasons"][flag]
    assert flag in summary and "barely move" in summary


def test_imp_match_against_the_180_degree_rotation_is_flagged(herzjesu, tmp_path):
    rotated = tmp_path / "rotated.png"
    Image.open(herzjesu[0]).rotate(180).save(rotated)
    _, data = match_json(herzjesu[0], rotated, tmp_path)
    # An image rotated in its plane is a homography: F is one of a family that fits, flagged.
    # (Its F in pixels looks rank 1, s2 / s1 ~ 6e-4, but so does every F in pixels.)
    assert f"degenerate:{HOMOGRAPHY}" in data["flags"]
    assert "homography explains" in data["reasons"][f"degenerate:{HOMOGRAPHY}"]
    _, data = match_json(herzjesu[0], rotated, tmp_path, "--focal", "500")
    assert f"degenerate:{PURE_ROTATION}" in data["flags"] and data["t"] is None and data["R"] is not None
    assert abs(np.degrees(np.arccos((np.trace(np.array(data["R"])) - 1) / 2)) - 180) < 2


@pytest.mark.parametrize("calibration", [[], ["--focal", "575"]], ids=["uncalibrated", "calibrated"])
def test_a_real_pair_has_no_degeneracy_flag(herzjesu, tmp_path, calibration):
    _, data = match_json(*herzjesu, tmp_path, *calibration)
    assert not [f for f in data["flags"] if f.startswith("degenerate")] and data["F"] is not None


def test_rank_one_is_judged_on_the_normalised_F():
    """A sound F has s2 / s1 ~ 1e-5 in pixels; only the normalised F tells a rank-1 one apart."""
    from impcli.robust.degeneracy import _normalized_F, diagnose

    R, t = rotation([0.3, 1, 0.1], 10), np.array([-1.0, 0.1, 0.2])
    x0, x1 = scene(R, t, noise=0.0, seed=5)
    E = np.cross(np.eye(3), t / np.linalg.norm(t)) @ R  # [t]x R
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    raw = np.linalg.svd(F, compute_uv=False)
    normalised = np.linalg.svd(_normalized_F(F, x0, x1), compute_uv=False)
    # 1e-2 here at f = 500 px; 1e-4 to 1e-6 on real photos (f ~ 1000+ px), where a test on the
    # pixel F flagged sound pairs as rank 1.
    assert raw[1] / raw[0] < 0.02 and normalised[1] / normalised[0] > 0.1
    sound = backend.TwoViewGeometry(inliers=np.ones(len(x0), bool), F=F)
    assert diagnose(x0, x1, sound, THRESHOLD) is None
    u, _, vt = np.linalg.svd(F)
    rank_one = backend.TwoViewGeometry(inliers=np.ones(len(x0), bool), F=np.outer(u[:, 0], vt[0]))
    degeneracy = diagnose(x0, x1, rank_one, THRESHOLD)
    assert degeneracy is not None and degeneracy.flag == RANK_ONE_F and degeneracy.drops == ("F",)


# --- one final geometry for every method (issue 41.3) -------------------------------------------


@pytest.mark.parametrize("baseline", ["mnn", "nnrt"])
def test_a_degenerate_pair_gets_the_same_flag_from_the_matcher_and_a_baseline(herzjesu, baseline):
    """An image against itself: IMP (through the Matcher) and a baseline say zero_baseline alike."""
    from impcli.evaluation.methods import BaselineMethod, parse_method
    from impcli.pipeline.matcher import Matcher

    matcher = Matcher(max_keypoints=256, resize=320, threads=1)
    feats = matcher.extract(herzjesu[0])
    Ks = (K, K)
    learned = matcher.match_features(feats, feats, *Ks)
    outcome = BaselineMethod(parse_method(baseline), matcher.options, "cpu").match(feats, feats, *Ks)
    flag = f"degenerate:{ZERO_BASELINE}"
    assert flag in learned.flags and flag in outcome.flags
    assert learned.t is None and outcome.t is None  # and neither reports a translation


def test_the_plain_final_estimator_is_opencv_ransac_on_the_same_matches():
    """final_estimator="opencv": findEssentialMat (RANSAC, 0.5 px / f, 0.99999) then recoverPose."""
    from impcli.geometry.epipolar import pixels_to_normalized
    from impcli.pipeline.geometry import final_geometry
    from impcli.pipeline.options import MatcherOptions

    x0, x1 = scene(rotation([0.3, 1, 0.1], 10), [-1.0, 0.1, 0.2], seed=6)
    x1[:60] = np.random.default_rng(6).uniform([0, 0], SIZE, (60, 2))  # outliers
    n0, n1 = pixels_to_normalized(x0, K), pixels_to_normalized(x1, K)
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.RANSAC, prob=0.99999, threshold=0.5 / K[0, 0])
    _, R, t, _ = cv2.recoverPose(E[:3], n0, n1, np.eye(3), mask=mask)
    cv2.setRNGSeed(0)
    plain = final_geometry(x0, x1, SIZE, SIZE, K, K, MatcherOptions(final_estimator="opencv"))
    np.testing.assert_allclose(plain.geometry.R, R, atol=1e-9)
    np.testing.assert_allclose(plain.geometry.t, t.ravel() / np.linalg.norm(t), atol=1e-9)
    ours = final_geometry(x0, x1, SIZE, SIZE, K, K, MatcherOptions())
    assert not plain.flags and not ours.flags and ours.geometry.has_pose
    # Without intrinsics there is no pose to take from OpenCV: both give the same F.
    cv2.setRNGSeed(0)
    f_plain = final_geometry(x0, x1, SIZE, SIZE, None, None, MatcherOptions(final_estimator="opencv"))
    cv2.setRNGSeed(0)
    f_ours = final_geometry(x0, x1, SIZE, SIZE, None, None, MatcherOptions())
    np.testing.assert_allclose(f_plain.geometry.F, f_ours.geometry.F)
