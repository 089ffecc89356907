"""The final pose fit on all inliers (robust.refine): hand-computed pieces and recovery of a known pose."""

from __future__ import annotations

import numpy as np
import pytest

from impcli.geometry.epipolar import essential_from_pose
from impcli.geometry.pose import angle_error_rotation, angle_error_translation
from impcli.robust.refine import refine_relative_pose, rotation_exp, sampson_residuals, tangent_basis


def test_rotation_exp_of_a_quarter_turn_about_z() -> None:
    R = rotation_exp(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(rotation_exp(np.zeros(3)), np.eye(3))


def test_tangent_basis_is_orthonormal_and_orthogonal_to_t() -> None:
    for t in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 2.0, -2.0]) / 3.0):
        B = tangent_basis(t)
        np.testing.assert_allclose(B.T @ B, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(t @ B, 0.0, atol=1e-12)


def test_sampson_residual_by_hand() -> None:
    # R = I, t = x: E = [t]x. x0 = (0, 0), x1 = (0.5, 0.1): x1^T E x0 = -0.1, and the four
    # gradient terms are (0, -1) from E x0 and (0, 1) from E^T x1, so the residual is -0.1 / sqrt(2).
    E = essential_from_pose(np.eye(3), np.array([1.0, 0.0, 0.0]))
    r = sampson_residuals(E, np.array([[0.0, 0.0]]), np.array([[0.5, 0.1]]))
    np.testing.assert_allclose(r, [-0.1 / np.sqrt(2.0)])


def _scene(rng: np.random.Generator, num: int = 300, noise: float = 1e-3):
    R = rotation_exp(np.array([0.05, -0.3, 0.02]))
    t = np.array([0.8, 0.1, 0.2])
    t /= np.linalg.norm(t)
    X0 = np.column_stack([rng.uniform(-2, 2, num), rng.uniform(-1.5, 1.5, num), rng.uniform(4, 8, num)])
    X1 = X0 @ R.T + t
    n0 = X0[:, :2] / X0[:, 2:] + rng.normal(0, noise, (num, 2))
    n1 = X1[:, :2] / X1[:, 2:] + rng.normal(0, noise, (num, 2))
    return R, t, n0, n1


def _errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    return angle_error_rotation(R, R_gt), angle_error_translation(t, t_gt)


def test_refinement_recovers_the_pose_from_a_perturbed_start() -> None:
    rng = np.random.default_rng(0)
    R_gt, t_gt, n0, n1 = _scene(rng)
    R0 = rotation_exp(np.array([0.02, 0.01, -0.015])) @ R_gt  # about 1.6 degrees off
    t0 = t_gt + np.array([0.0, 0.08, -0.05])
    start = _errors(R0, t0 / np.linalg.norm(t0), R_gt, t_gt)
    R, t = refine_relative_pose(R0, t0, n0, n1, scale=2e-3)
    err_R, err_t = _errors(R, t, R_gt, t_gt)
    assert start[0] > 1.0 and start[1] > 3.0
    assert err_R < 0.1 and err_t < 0.5, (err_R, err_t)
    assert np.linalg.norm(t) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_refinement_holds_against_gross_outliers() -> None:
    rng = np.random.default_rng(1)
    R_gt, t_gt, n0, n1 = _scene(rng)
    bad = rng.random(len(n1)) < 0.15
    n1[bad] = rng.uniform(-0.6, 0.6, (int(bad.sum()), 2))
    R0 = rotation_exp(np.array([0.01, -0.01, 0.01])) @ R_gt
    R, t = refine_relative_pose(R0, t_gt, n0, n1, scale=2e-3)
    err_R, err_t = _errors(R, t, R_gt, t_gt)
    assert err_R < 0.2 and err_t < 1.0, (err_R, err_t)


def test_too_few_matches_return_the_input_pose() -> None:
    rng = np.random.default_rng(2)
    R_gt, t_gt, n0, n1 = _scene(rng, num=5)
    R, t = refine_relative_pose(R_gt, 2 * t_gt, n0, n1, scale=1e-3)
    np.testing.assert_array_equal(R, R_gt)
    np.testing.assert_allclose(t, t_gt)


def test_the_final_estimate_refits_the_pose_and_keeps_E_F_R_t_one_model() -> None:
    """estimate_pose(refine=True) on pixels: on RANSAC's inliers the refit pose explains the
    matches better (lower robust Sampson cost) in every scene and is no further from the
    truth on average; E = [t]x R and F = K1^-T E K0^-1 still hold, with the same inliers."""
    from impcli.geometry.epipolar import fundamental_from_essential, normalize_F
    from impcli.pipeline.geometry import estimate_pose

    K = np.array([[800.0, 0.0, 512.0], [0.0, 800.0, 384.0], [0.0, 0.0, 1.0]])
    scale = 1.6 / 800.0

    def cost(g, n0, n1) -> float:
        r = sampson_residuals(essential_from_pose(g.R, g.t), n0[g.inliers], n1[g.inliers])
        return float(np.sum(np.log1p((r / scale) ** 2)))

    plain_errors, refined_errors = [], []
    for seed in range(6):
        rng = np.random.default_rng(10 + seed)
        R_gt, t_gt, n0, n1 = _scene(rng, num=400, noise=1.5 / 800)
        bad = rng.random(len(n1)) < 0.3
        n1[bad] = rng.uniform(-0.5, 0.5, (int(bad.sum()), 2))
        x0 = n0 @ K[:2, :2].T + K[:2, 2]
        x1 = n1 @ K[:2, :2].T + K[:2, 2]
        args = (x0, x1, (1024, 768), (1024, 768), K, K, 1.6, 0.9999)
        plain = estimate_pose(*args).geometry
        refined = estimate_pose(*args, refine=True).geometry
        np.testing.assert_array_equal(refined.inliers, plain.inliers)
        assert cost(refined, n0, n1) < cost(plain, n0, n1)
        plain_errors.append(max(_errors(plain.R, plain.t, R_gt, t_gt)))
        refined_errors.append(max(_errors(refined.R, refined.t, R_gt, t_gt)))
        np.testing.assert_allclose(refined.E, essential_from_pose(refined.R, refined.t), atol=1e-12)
        np.testing.assert_allclose(refined.F, normalize_F(fundamental_from_essential(refined.E, K, K)), atol=1e-12)
    assert np.mean(refined_errors) <= np.mean(plain_errors), (refined_errors, plain_errors)
