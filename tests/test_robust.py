"""OpenCV robust estimators: a synthetic scene with outliers, and inputs that must not raise."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from impcli.geometry.epipolar import fundamental_from_essential, normalize_F, sampson_distance
from impcli.geometry.homography import corner_error
from impcli.geometry.pose import angle_error_rotation, angle_error_translation
from impcli.robust import (
    DEGENERATE,
    ESTIMATOR_FAILED,
    INVALID_INPUT,
    TOO_FEW_INLIERS,
    TOO_FEW_MATCHES,
    TwoViewGeometry,
    estimate_essential,
    estimate_fundamental,
    estimate_homography,
)
from impcli.robust import opencv as backend

K0 = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
K1 = np.array([[550.0, 0.0, 330.0], [0.0, 540.0, 250.0], [0.0, 0.0, 1.0]])
R_GT = cv2.Rodrigues(np.array([0.3, 1.0, 0.1]) / np.linalg.norm([0.3, 1.0, 0.1]) * math.radians(15.0))[0]
T_GT = np.array([-1.0, 0.15, 0.3])
SIZE = np.array([640.0, 480.0])


def noisy_scene(n: int = 300, outlier_ratio: float = 0.3, noise_px: float = 0.3, seed: int = 0):
    """Matches of a random 3D scene (depths 3..10) with Gaussian noise and uniform outliers.

    Returns x0, x1 (n, 2) and the boolean truth `is_inlier`.
    """
    rng = np.random.default_rng(seed)
    u = rng.uniform([0, 0], SIZE, (4 * n, 2))
    X0 = np.c_[u, np.ones(len(u))] @ np.linalg.inv(K0).T * rng.uniform(3, 10, (4 * n, 1))
    X1 = X0 @ R_GT.T + T_GT
    x1 = X1 @ K1.T
    x1 = x1[:, :2] / x1[:, 2:]
    visible = (X1[:, 2] > 0) & np.all((x1 >= 0) & (x1 < SIZE), axis=1)
    x0, x1 = u[visible][:n], x1[visible][:n]
    x0 = x0 + rng.normal(0, noise_px, x0.shape)
    x1 = x1 + rng.normal(0, noise_px, x1.shape)
    is_inlier = np.ones(n, dtype=bool)
    is_inlier[rng.choice(n, int(round(outlier_ratio * n)), replace=False)] = False
    x1[~is_inlier] = rng.uniform([0, 0], SIZE, ((~is_inlier).sum(), 2))
    return x0, x1, is_inlier


def pose_of_F(F, x0, x1, inliers):
    """The pose implied by F and the intrinsics (for checking F against the truth)."""
    E = K1.T @ F @ K0
    _, R, t, _ = cv2.recoverPose(
        E,
        cv2.undistortPoints(x0[inliers].reshape(-1, 1, 2), K0, None).reshape(-1, 2),
        cv2.undistortPoints(x1[inliers].reshape(-1, 1, 2), K1, None).reshape(-1, 2),
        np.eye(3),
    )
    return R, t.ravel()


# --------------------------------------------------------------------------------------
# A scene with 30 % outliers
# --------------------------------------------------------------------------------------


def test_fundamental_recovers_pose_and_inliers():
    x0, x1, truth = noisy_scene()
    geo = estimate_fundamental(x0, x1)
    assert geo.flag is None and geo.F is not None
    assert np.linalg.norm(geo.F) == pytest.approx(1.0)
    assert geo.inliers.dtype == bool and geo.inliers.shape == (300,)
    assert np.mean(geo.inliers == truth) >= 0.95
    assert np.mean(geo.inliers[~truth]) <= 0.05  # outliers flagged
    assert geo.num_inliers == np.count_nonzero(geo.inliers)
    assert geo.inlier_ratio == pytest.approx(geo.num_inliers / 300)
    R, t = pose_of_F(geo.F, x0, x1, geo.inliers)
    assert angle_error_rotation(R, R_GT) < 1.0
    assert angle_error_translation(t, T_GT) < 1.0
    # The estimate agrees with the ground-truth F where it matters: on the true inliers.
    F_true = normalize_F(fundamental_from_essential(np.cross(np.eye(3), T_GT) @ R_GT, K0, K1))
    assert np.median(sampson_distance(geo.F, x0[truth], x1[truth])) < 4 * np.median(
        sampson_distance(F_true, x0[truth], x1[truth])
    )


@pytest.mark.parametrize("method", ["accurate", "magsac"])
def test_essential_recovers_pose_and_inliers(method):
    x0, x1, truth = noisy_scene()
    geo = estimate_essential(x0, x1, K0, K1, method=method)
    assert geo.flag is None and geo.has_pose
    assert angle_error_rotation(geo.R, R_GT) < 1.0
    assert angle_error_translation(geo.t, T_GT) < 1.0
    assert np.linalg.norm(geo.t) == pytest.approx(1.0)
    np.testing.assert_allclose(geo.E, np.cross(np.eye(3), geo.t) @ geo.R, atol=1e-12)  # E = [t]x R
    assert np.mean(geo.inliers == truth) >= 0.95
    assert np.mean(geo.inliers[~truth]) <= 0.05
    # F is the pixel form of E.
    np.testing.assert_allclose(geo.F, normalize_F(fundamental_from_essential(geo.E, K0, K1)), atol=1e-12)


def test_homography_on_a_plane_with_outliers():
    rng = np.random.default_rng(1)
    H_gt = np.array([[0.9, 0.05, 20.0], [-0.04, 1.1, -10.0], [1e-4, -5e-5, 1.0]])
    x0 = rng.uniform([0, 0], SIZE, (200, 2))
    x1 = cv2.perspectiveTransform(x0.reshape(-1, 1, 2), H_gt).reshape(-1, 2) + rng.normal(0, 0.5, (200, 2))
    truth = np.ones(200, dtype=bool)
    truth[:60] = False
    x1[:60] = rng.uniform([0, 0], SIZE, (60, 2))
    geo = estimate_homography(x0, x1)
    assert geo.flag is None and geo.H is not None and geo.H[2, 2] == pytest.approx(1.0)
    assert corner_error(geo.H, H_gt, 640, 480) < 1.0
    assert np.mean(geo.inliers == truth) >= 0.95


def test_the_threshold_scales_with_the_larger_image():
    from impcli.pipeline.geometry import ransac_threshold_px

    assert ransac_threshold_px((640, 480), (640, 480), 1.0) == pytest.approx(1.0)
    assert ransac_threshold_px((1200, 1600), (640, 480), 0.5) == pytest.approx(1.25)
    assert ransac_threshold_px((640, 480), (1200, 1600), 0.5) == pytest.approx(1.25)


def test_the_final_threshold_is_in_pixels_of_the_working_image():
    """1 px of a 1024 px working image is 3 px of a 3072 px photo; a small image is not upscaled."""
    from impcli.pipeline.geometry import detection_side, ransac_threshold_px

    big, small = (3072, 2048), (640, 480)
    assert ransac_threshold_px(big, big, 1.0, reference=detection_side(big, big, 1024)) == pytest.approx(3.0)
    assert ransac_threshold_px(small, small, 1.0, reference=detection_side(small, small, 1024)) == pytest.approx(1.0)
    assert detection_side(big, small, None) == 3072


# --------------------------------------------------------------------------------------
# Inputs that must give "no model" without raising
# --------------------------------------------------------------------------------------


def _check_failure(geo: TwoViewGeometry, n: int, flag: str) -> None:
    assert geo.flag == flag
    assert geo.F is None and geo.E is None and geo.R is None and geo.t is None and geo.H is None
    assert geo.inliers.shape == (n,) and geo.inliers.dtype == bool and not geo.inliers.any()
    assert geo.num_inliers == 0


@pytest.mark.parametrize("n", [0, 1, 5, 7])
def test_too_few_matches(n):
    x0, x1, _ = noisy_scene(seed=4)
    _check_failure(estimate_fundamental(x0[:n], x1[:n]), n, TOO_FEW_MATCHES)
    if n < 5:
        _check_failure(estimate_essential(x0[:n], x1[:n], K0, K1), n, TOO_FEW_MATCHES)
    if n < 4:
        _check_failure(estimate_homography(x0[:n], x1[:n]), n, TOO_FEW_MATCHES)


def test_empty_input_of_any_shape():
    _check_failure(estimate_fundamental(np.zeros((0,)), np.zeros((0, 2))), 0, TOO_FEW_MATCHES)


def test_collinear_points_are_degenerate():
    s = np.linspace(0.0, 1.0, 40)[:, None]
    x0 = np.array([10.0, 20.0]) + s * np.array([600.0, 400.0])
    x1 = x0 + np.array([5.0, -3.0]) + s * np.array([10.0, 0.0])
    _check_failure(estimate_fundamental(x0, x1), 40, DEGENERATE)
    _check_failure(estimate_essential(x0, x1, K0, K1), 40, DEGENERATE)
    _check_failure(estimate_homography(x0, x1), 40, DEGENERATE)
    # Collinear in one image only is just as undetermined.
    x0_scene, x1_scene, _ = noisy_scene(n=40, outlier_ratio=0.0, seed=5)
    _check_failure(estimate_fundamental(x0_scene, x1), 40, DEGENERATE)
    # All points in one place.
    _check_failure(estimate_fundamental(np.ones((20, 2)), np.ones((20, 2))), 20, DEGENERATE)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_flagged(bad):
    x0, x1, _ = noisy_scene(seed=6)
    x0 = x0.copy()
    x0[17, 1] = bad
    _check_failure(estimate_fundamental(x0, x1), 300, INVALID_INPUT)
    _check_failure(estimate_essential(x0, x1, K0, K1), 300, INVALID_INPUT)
    _check_failure(estimate_homography(x0, x1), 300, INVALID_INPUT)


def test_mismatched_lengths_are_a_programming_error():
    with pytest.raises(ValueError):
        estimate_fundamental(np.zeros((10, 2)), np.zeros((11, 2)))


def test_pure_noise_gives_no_confident_model():
    rng = np.random.default_rng(7)
    x0, x1 = rng.uniform([0, 0], SIZE, (100, 2)), rng.uniform([0, 0], SIZE, (100, 2))
    geo = estimate_fundamental(x0, x1, threshold_px=0.5)
    # Random matches may still fit some F; what matters is that nothing raises and the
    # result is self-consistent.
    assert (geo.F is None) == (geo.flag is not None)
    assert geo.inliers.shape == (100,)


# --------------------------------------------------------------------------------------
# What OpenCV may return or raise, simulated
# --------------------------------------------------------------------------------------


def _fake(result=None, exc=None):
    def fake(*args, **kwargs):
        if exc is not None:
            raise exc
        return result

    return fake


def test_opencv_exception_is_caught(monkeypatch):
    x0, x1, _ = noisy_scene(seed=8)
    error = cv2.error("OpenCV(5.1.0) solvePoly: Assertion failed")
    monkeypatch.setattr(backend.cv2, "findFundamentalMat", _fake(exc=error))
    monkeypatch.setattr(backend.cv2, "findEssentialMat", _fake(exc=error))
    monkeypatch.setattr(backend.cv2, "findHomography", _fake(exc=error))
    _check_failure(estimate_fundamental(x0, x1), 300, ESTIMATOR_FAILED)
    _check_failure(estimate_essential(x0, x1, K0, K1), 300, ESTIMATOR_FAILED)
    _check_failure(estimate_homography(x0, x1), 300, ESTIMATOR_FAILED)


def test_recover_pose_exception_is_caught(monkeypatch):
    x0, x1, _ = noisy_scene(seed=8)
    monkeypatch.setattr(backend.cv2, "recoverPose", _fake(exc=cv2.error("simulated")))
    _check_failure(estimate_essential(x0, x1, K0, K1), 300, ESTIMATOR_FAILED)


def test_opencv_odd_returns(monkeypatch):
    x0, x1, truth = noisy_scene(seed=9)
    mask = truth.astype(np.uint8).reshape(-1, 1)
    F = np.arange(1.0, 10.0).reshape(3, 3)
    # Several solutions stacked (3k x 3): the first is used.
    monkeypatch.setattr(backend.cv2, "findFundamentalMat", _fake((np.vstack([F, -F, 2 * F]), mask)))
    geo = estimate_fundamental(x0, x1)
    np.testing.assert_allclose(geo.F, normalize_F(F))
    np.testing.assert_array_equal(geo.inliers, truth)
    for result, flag in [
        ((None, None), ESTIMATOR_FAILED),
        ((np.full((3, 3), np.nan), mask), ESTIMATOR_FAILED),
        ((np.zeros((3, 3)), mask), ESTIMATOR_FAILED),
        ((np.ones((2, 3)), mask), ESTIMATOR_FAILED),
        ((F, np.r_[np.ones(7), np.zeros(293)].astype(np.uint8)), TOO_FEW_INLIERS),
    ]:
        monkeypatch.setattr(backend.cv2, "findFundamentalMat", _fake(result))
        _check_failure(estimate_fundamental(x0, x1), 300, flag)


def test_unknown_method_is_a_programming_error():
    x0, x1, _ = noisy_scene(seed=10)
    with pytest.raises(ValueError):
        estimate_fundamental(x0, x1, method="bogus")
