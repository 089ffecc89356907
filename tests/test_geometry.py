"""Geometry layer: hand-computed cases for epipolar errors, poses, homographies and AUC."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from impcli import ImpError
from impcli.geometry.epipolar import (
    _smallest_eigenvector,
    essential_from_pose,
    fundamental_from_essential,
    normalize_F,
    normalize_F_torch,
    pixels_to_normalized,
    sampson_band_torch,
    sampson_distance,
    sampson_distance_matrix,
    sampson_distance_matrix_torch,
    sampson_distance_torch,
    skew,
    symmetric_epipolar_distance,
    weighted_eight_point,
)
from impcli.geometry.homography import corner_error, warp_points
from impcli.geometry.metrics import pose_auc
from impcli.geometry.pose import (
    angle_error_rotation,
    angle_error_translation,
    default_intrinsics,
    intrinsics_from_array,
    intrinsics_from_string,
    pose_change,
    pose_from_T,
    relative_pose_error,
)

# --------------------------------------------------------------------------------------
# A small synthetic scene: points seen by two pinhole cameras, X1 = R X0 + t.
# --------------------------------------------------------------------------------------

K0 = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
K1 = np.array([[550.0, 0.0, 330.0], [0.0, 540.0, 250.0], [0.0, 0.0, 1.0]])


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(degrees))[0]


R_GT = rotation([0.3, 1.0, 0.1], 15.0)
T_GT = np.array([-1.0, 0.15, 0.3])


def scene(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n noise-free matches (pixels) of random 3D points at depths 3..10 visible in both views."""
    rng = np.random.default_rng(seed)
    u = rng.uniform([0, 0], [640, 480], (4 * n, 2))
    X0 = np.c_[u, np.ones(len(u))] @ np.linalg.inv(K0).T * rng.uniform(3, 10, (4 * n, 1))
    X1 = X0 @ R_GT.T + T_GT
    x1 = X1 @ K1.T
    x1 = x1[:, :2] / x1[:, 2:]
    visible = (X1[:, 2] > 0) & np.all((x1 >= 0) & (x1 < [640, 480]), axis=1)
    assert visible.sum() >= n
    return u[visible][:n], x1[visible][:n]


def F_gt() -> np.ndarray:
    return normalize_F(fundamental_from_essential(essential_from_pose(R_GT, T_GT), K0, K1))


# A rectified pair: same K, pure x translation. Then F = [e_x]_x / f up to scale, so the
# epipolar constraint reads y0 = y1, and every Sampson quantity can be computed by hand.
K_RECT = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
T_RECT = np.eye(4)
T_RECT[:3, 3] = [1.0, 0.0, 0.0]


def F_rectified() -> np.ndarray:
    return fundamental_from_essential(essential_from_pose(np.eye(3), [1.0, 0.0, 0.0]), K_RECT, K_RECT)


# --------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------


def skew_torch(v: torch.Tensor) -> torch.Tensor:
    """Batched [v]x for v of shape (..., 3): the torch twin of skew, checked against it here."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rows = [torch.stack([zero, -z, y], dim=-1), torch.stack([z, zero, -x], dim=-1), torch.stack([-y, x, zero], dim=-1)]
    return torch.stack(rows, dim=-2)


def test_skew_is_the_cross_product():
    v, w = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0, -1.0])
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w))
    np.testing.assert_allclose(skew(v), -skew(v).T)
    np.testing.assert_allclose(skew_torch(torch.tensor(v)).numpy(), skew(v))


def test_essential_of_pure_x_translation_by_hand():
    # [t]x for t = (1, 0, 0); with R = I this is E, and x1^T E x0 = y0 - y1 for z = 1.
    E = essential_from_pose(np.eye(3), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(E, [[0, 0, 0], [0, 0, -1], [0, 1, 0]])
    x0, x1 = np.array([0.3, 0.2, 1.0]), np.array([-0.1, 0.5, 1.0])
    assert x1 @ E @ x0 == pytest.approx(0.2 - 0.5)


def test_essential_and_fundamental_vanish_on_scene_points():
    x0, x1 = scene(30)
    E = essential_from_pose(R_GT, T_GT)
    n0 = np.c_[pixels_to_normalized(x0, K0), np.ones(30)]
    n1 = np.c_[pixels_to_normalized(x1, K1), np.ones(30)]
    assert np.abs(np.sum(n1 * (n0 @ E.T), axis=1)).max() < 1e-12
    assert np.sqrt(sampson_distance(F_gt(), x0, x1)).max() < 1e-9


def test_normalize_F_fixes_scale_and_sign():
    F = F_gt()
    assert np.linalg.norm(F) == pytest.approx(1.0)
    assert F.flat[np.argmax(np.abs(F))] > 0
    np.testing.assert_allclose(normalize_F(-3.7 * F), F, atol=1e-15)
    np.testing.assert_allclose(normalize_F_torch(torch.tensor(-3.7 * F)).numpy(), F, atol=1e-15)
    with pytest.raises(ValueError):
        normalize_F(np.zeros((3, 3)))


# --------------------------------------------------------------------------------------
# Epipolar errors
# --------------------------------------------------------------------------------------


def test_sampson_rectified_by_hand():
    # F = (1/f) [[0,0,0],[0,0,-1],[0,1,0]]: x1^T F x0 = (y0 - y1) / f, and the four gradient
    # terms are (F x0)_2^2 = (F^T x1)_2^2 = 1/f^2, the others 0, so the squared Sampson
    # error of a vertical offset d is (d/f)^2 / (2/f^2) = d^2 / 2, whatever the disparity.
    F = F_rectified()
    x0 = np.array([[100.0, 50.0], [400.0, 300.0], [250.0, 120.0]])
    x1 = x0 + np.array([[-30.0, 0.0], [-5.0, 2.0], [-80.0, -2.0]])
    np.testing.assert_allclose(sampson_distance(F, x0, x1), [0.0, 2.0, 2.0], atol=1e-12)
    # Independent of the scale of F.
    np.testing.assert_allclose(sampson_distance(-1e4 * F, x0, x1), [0.0, 2.0, 2.0], atol=1e-12)


def test_sampson_matrix_agrees_with_pairwise_and_chunks():
    rng = np.random.default_rng(1)
    x0, x1 = rng.uniform(0, 640, (37, 2)), rng.uniform(0, 640, (53, 2))
    F = F_gt()
    naive = np.array([[sampson_distance(F, a[None], b[None])[0] for b in x1] for a in x0])
    # A tiny chunk forces many blocks, each row block divided separately.
    np.testing.assert_allclose(sampson_distance_matrix(F, x0, x1, chunk_elements=100), naive, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sampson_distance_matrix(F, x0, x1), naive, rtol=1e-9, atol=1e-12)
    assert sampson_distance_matrix(F, x0[:0], x1).shape == (0, 53)


def test_sampson_torch_twins_match_numpy_and_batch():
    rng = np.random.default_rng(2)
    x0, x1 = scene(20)
    x1 = x1 + rng.normal(0, 1.0, x1.shape)
    F = F_gt()
    ref = sampson_distance(F, x0, x1)
    Ft, x0t, x1t = (torch.tensor(a) for a in (F, x0, x1))
    np.testing.assert_allclose(sampson_distance_torch(Ft, x0t, x1t).numpy(), ref, rtol=1e-9, atol=1e-12)
    batched = sampson_distance_torch(torch.stack([Ft, 2 * Ft]), torch.stack([x0t, x0t]), torch.stack([x1t, x1t]))
    np.testing.assert_allclose(batched.numpy(), np.stack([ref, ref]), rtol=1e-9, atol=1e-12)
    mat = sampson_distance_matrix_torch(Ft, x0t, x1t).numpy()
    np.testing.assert_allclose(mat, sampson_distance_matrix(F, x0, x1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.diag(mat), ref, rtol=1e-9, atol=1e-12)


def test_sampson_band_by_hand():
    # F = [t]x for t = (1, 0, 0) (a pure sideways translation, identity intrinsics): epipolar
    # lines are rows, x1^T F x0 = y0 - y1 and the Sampson distance is |y0 - y1| / sqrt(2).
    F = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    x0 = torch.tensor([[10.0, 100.0], [300.0, 200.0]])
    x1 = torch.tensor([[50.0, 100.0], [10.0, 102.0], [400.0, 203.0], [5.0, 300.0]])
    band = sampson_band_torch(F, x0, x1, threshold=2.0)  # in the band: |dy| <= 2 sqrt(2) = 2.83
    expected = torch.tensor([[True, True, False, False], [False, False, False, False]])
    assert torch.equal(band, expected)  # (200, 203): 3 / sqrt(2) = 2.12, just outside
    assert sampson_band_torch(F, x0, x1, threshold=2.2)[1, 2]


def test_sampson_band_agrees_with_the_float64_distances():
    # Real-looking F over ten decades of scale and image-sized coordinates: the float32
    # conditioned test disagrees only where the distance is within 1e-4 of the threshold.
    rng = np.random.default_rng(5)
    disagreements = 0
    for _ in range(10):
        F = F_gt() * 10 ** rng.uniform(-5, 5)
        x0 = torch.tensor(rng.uniform(0, 1024, (400, 2)))
        x1 = torch.tensor(rng.uniform(0, 680, (300, 2)))
        threshold = rng.uniform(1, 20)
        dist = sampson_distance_matrix_torch(torch.tensor(F), x0, x1).sqrt()
        band = sampson_band_torch(torch.tensor(F), x0.float(), x1.float(), threshold)
        differ = band != (dist <= threshold)
        disagreements += int(differ.sum())
        assert (dist[differ] / threshold - 1).abs().max().item() < 1e-4 if differ.any() else True
        assert band.sum() > 0
    assert disagreements <= 2


def test_sampson_is_finite_at_the_epipole():
    # x0 at the epipole of image 0 (F x0 = 0) and x1 at that of image 1: 0/0 in the formula.
    F = F_gt()
    e0 = np.linalg.svd(F)[2][-1]
    e1 = np.linalg.svd(F.T)[2][-1]
    x0, x1 = (e0[:2] / e0[2])[None], (e1[:2] / e1[2])[None]
    assert np.isfinite(sampson_distance(F, x0, x1)).all()
    d = sampson_distance_torch(torch.tensor(F, requires_grad=True), torch.tensor(x0), torch.tensor(x1))
    d.sum().backward()
    assert torch.isfinite(d).all()


def test_symmetric_epipolar_distance_rectified_by_hand():
    # In normalised coordinates a vertical offset d px is d/f, its distance to the epipolar
    # line (horizontal) in each image; SuperGlue's error sums the two squares: 2 (d/f)^2.
    x0 = np.array([[100.0, 50.0], [400.0, 300.0]])
    x1 = x0 + np.array([[-30.0, 0.0], [-5.0, 2.0]])
    expected = [0.0, 2 * (2.0 / 500.0) ** 2]
    d = symmetric_epipolar_distance(x0, x1, K_RECT, K_RECT, T_RECT)
    np.testing.assert_allclose(d, expected, atol=1e-15)
    E = essential_from_pose(np.eye(3), [7.0, 0.0, 0.0])  # scale of t does not matter
    np.testing.assert_allclose(symmetric_epipolar_distance(x0, x1, K_RECT, K_RECT, E=E), expected, atol=1e-15)
    with pytest.raises(ValueError):
        symmetric_epipolar_distance(x0, x1, K_RECT, K_RECT)


def test_symmetric_epipolar_distance_on_scene():
    x0, x1 = scene(30)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_GT, T_GT
    assert symmetric_epipolar_distance(x0, x1, K0, K1, T).max() < 1e-20
    shuffled = symmetric_epipolar_distance(x0, x1[::-1], K0, K1, T)
    assert np.median(shuffled) > 5e-4  # wrong matches fail SuperGlue's precision threshold


# --------------------------------------------------------------------------------------
# Weighted eight-point
# --------------------------------------------------------------------------------------


def test_eight_point_matches_opencv_and_ground_truth():
    x0, x1 = scene(40)
    F_cv, _ = cv2.findFundamentalMat(x0, x1, cv2.FM_8POINT)
    F = weighted_eight_point(torch.tensor(x0), torch.tensor(x1)).numpy()
    np.testing.assert_allclose(F, normalize_F(F_cv), atol=1e-6)
    np.testing.assert_allclose(F, F_gt(), atol=1e-9)
    h0, h1 = np.c_[x0, np.ones(40)], np.c_[x1, np.ones(40)]
    assert np.abs(np.sum(h1 * (h0 @ F.T), axis=1)).max() < 1e-9
    assert np.linalg.svd(F, compute_uv=False)[2] < 1e-12  # rank 2


def test_eight_point_with_noise_still_matches_opencv():
    # Same normalisation (centroid, mean distance sqrt 2) and rank-2 projection as OpenCV.
    rng = np.random.default_rng(3)
    x0, x1 = scene(40)
    x0, x1 = x0 + rng.normal(0, 0.5, x0.shape), x1 + rng.normal(0, 0.5, x1.shape)
    F_cv, _ = cv2.findFundamentalMat(x0, x1, cv2.FM_8POINT)
    F = weighted_eight_point(torch.tensor(x0), torch.tensor(x1)).numpy()
    np.testing.assert_allclose(F, normalize_F(F_cv), atol=1e-6)


def test_eight_point_zero_weights_ignore_outliers_and_batch():
    rng = np.random.default_rng(4)
    x0, x1 = scene(40)
    x1_bad = x1.copy()
    x1_bad[:12] = rng.uniform([0, 0], [640, 480], (12, 2))
    w = np.ones(40)
    w[:12] = 0.0
    F = weighted_eight_point(torch.tensor(x0), torch.tensor(x1_bad), torch.tensor(w), eps=0.0).numpy()
    np.testing.assert_allclose(F, F_gt(), atol=1e-9)
    batch = weighted_eight_point(
        torch.tensor(np.stack([x0, x0])), torch.tensor(np.stack([x1, x1_bad])), torch.tensor(np.stack([np.ones(40), w]))
    )
    assert batch.shape == (2, 3, 3)
    np.testing.assert_allclose(batch[0].numpy(), F_gt(), atol=1e-9)
    np.testing.assert_allclose(batch[1].numpy(), F_gt(), atol=1e-6)  # eps = 1e-8 floor on weights


def test_eight_point_gradcheck():
    # Noisy points, so that the weights actually change F (on exact points every weighting
    # gives the same F and the gradient is identically zero). Twelve points, a wide scene.
    #
    # Sign ambiguity: an eigenvector is defined up to sign, so a raw 8-point F would flip
    # sign arbitrarily and a finite-difference check would be meaningless. We check (a) F
    # itself, which weighted_eight_point returns sign-fixed (largest entry positive, locally
    # constant sign), and (b) a sign-invariant function of F, the Sampson error of held-out
    # matches, which is what the training loss uses.
    rng = np.random.default_rng(5)
    x0, x1 = scene(18, seed=5)
    x0 = x0 + rng.normal(0, 1.0, x0.shape)
    x1 = x1 + rng.normal(0, 1.0, x1.shape)
    p0, p1 = torch.tensor(x0[:12]), torch.tensor(x1[:12])
    h0, h1 = torch.tensor(x0[12:]), torch.tensor(x1[12:])
    weights = torch.tensor(rng.uniform(0.3, 1.0, 12), requires_grad=True)

    # Entries of a pixel-space F span 1e-6 .. 1 (Jacobians down to 1e-7), so the absolute
    # tolerance is far below the default 1e-5, which would pass the small entries blindly.
    tight = dict(eps=1e-4, atol=1e-9, rtol=1e-4)
    assert torch.autograd.gradcheck(lambda w: weighted_eight_point(p0, p1, w), (weights,), **tight)
    assert torch.autograd.gradcheck(
        lambda w: sampson_distance_torch(weighted_eight_point(p0, p1, w), h0, h1), (weights,), eps=1e-4, atol=1e-7
    )
    points = p0.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: weighted_eight_point(x, p1, weights.detach()), (points,), **tight)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "weights",
    [
        np.zeros(20),  # nothing to fit
        np.r_[np.ones(5), np.zeros(15)],  # fewer than eight points: a repeated smallest eigenvalue
        np.r_[np.ones(1), np.zeros(19)],  # a single point
    ],
)
def test_eight_point_degenerate_weights_stay_finite(weights, dtype):
    x0, x1 = scene(20)
    w = torch.tensor(weights, dtype=dtype, requires_grad=True)
    a = torch.tensor(x0, dtype=dtype, requires_grad=True)
    for eps in (1e-8, 0.0):
        F = weighted_eight_point(a, torch.tensor(x1, dtype=dtype), w, eps=eps)
        loss = sampson_distance_torch(F, a, torch.tensor(x1, dtype=dtype)).mean()
        w.grad, a.grad = None, None
        loss.backward()
        assert torch.isfinite(F).all() and torch.isfinite(loss)
        assert torch.isfinite(w.grad).all() and torch.isfinite(a.grad).all()


def test_eight_point_with_fewer_than_eight_points_stays_finite():
    x0, x1 = scene(5)
    a = torch.tensor(x0, requires_grad=True)
    F = weighted_eight_point(a, torch.tensor(x1))
    F.square().sum().backward()
    assert torch.isfinite(F).all() and torch.isfinite(a.grad).all()


def test_smallest_eigenvector_backward_survives_ties():
    # The rank-2 step differentiates the smallest eigenvector of F^T F, whose two LARGER
    # eigenvalues are equal for an essential-like F. torch.linalg.eigh's backward divides by
    # every eigenvalue gap and returns NaN there (torch 2.13); ours only uses the gaps to the
    # smallest.
    # By hand, for A = diag(0, 1, 1) and loss g . v0 with g = (1, 2, 3):
    # dv0 = sum_i v_i (v_i^T dA v0) / (0 - 1), so dL/dA = -(e1 * 2 + e2 * 3) e0^T, symmetrised.
    A = torch.diag(torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64)).requires_grad_()
    g = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    v0 = _smallest_eigenvector(A)
    (v0 * v0[0].sign() * g).sum().backward()
    expected = torch.tensor([[0.0, -1.0, -1.5], [-1.0, 0.0, 0.0], [-1.5, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(A.grad, expected)
    # Generic symmetric input: gradcheck the sign-invariant projector v0 v0^T.
    B = torch.randn(5, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    B = (B + B.T).requires_grad_()
    def projector(M):
        v = _smallest_eigenvector((M + M.T) / 2)
        return torch.outer(v, v)

    assert torch.autograd.gradcheck(projector, (B,))


# --------------------------------------------------------------------------------------
# Poses
# --------------------------------------------------------------------------------------


def test_rotation_errors_by_hand():
    assert angle_error_rotation(rotation([0, 0, 1], 90), np.eye(3)) == pytest.approx(90.0)
    assert angle_error_rotation(np.eye(3), np.eye(3)) == 0.0
    assert angle_error_rotation(rotation([1, 2, 3], 180), np.eye(3)) == pytest.approx(180.0)
    # The error is the angle of the relative rotation, not a difference of angles.
    assert angle_error_rotation(rotation([1, 0, 0], 10), rotation([1, 0, 0], 35)) == pytest.approx(25.0)
    # Sub-millidegree errors stay accurate (arccos would lose them to rounding).
    assert angle_error_rotation(rotation([0, 1, 0], 1e-5), np.eye(3)) == pytest.approx(1e-5, rel=1e-6)


def test_translation_errors_fold_the_sign():
    assert angle_error_translation([1, 0, 0], [-2, 0, 0]) == 0.0  # antiparallel: E cannot tell
    assert angle_error_translation([1, 0, 0], [0, 3, 0]) == pytest.approx(90.0)
    assert angle_error_translation([1, 0, 0], [math.cos(math.radians(150)), math.sin(math.radians(150)), 0]) == (
        pytest.approx(30.0)
    )
    assert math.isnan(angle_error_translation([0, 0, 0], [1, 0, 0]))


def test_pose_change_and_relative_error():
    R_a, t_a = rotation([0, 0, 1], 20), np.array([1.0, 0.0, 0.0])
    R_b, t_b = rotation([0, 0, 1], 21.5), np.array([-1.0, 0.0, 0.0])
    dR, dt = pose_change(R_a, t_a, R_b, t_b)
    assert dR == pytest.approx(1.5) and dt == pytest.approx(0.0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_b, [0.0, 2.0, 0.0]
    err_R, err_t = relative_pose_error(T, R_a, t_a)  # rotation first
    assert err_R == pytest.approx(1.5) and err_t == pytest.approx(90.0)
    R, t = pose_from_T(T)
    np.testing.assert_array_equal(R, R_b)
    np.testing.assert_array_equal(t, [0.0, 2.0, 0.0])
    with pytest.raises(ValueError):
        pose_from_T(np.eye(3))


def test_default_intrinsics():
    K = default_intrinsics(640, 480)
    np.testing.assert_allclose(K, [[768.0, 0.0, 319.5], [0.0, 768.0, 239.5], [0.0, 0.0, 1.0]])
    with pytest.raises(ImpError):
        default_intrinsics(0, 480)


def test_intrinsics_parsing():
    K = intrinsics_from_string("500, 510,320.5,240")
    np.testing.assert_allclose(K, [[500.0, 0.0, 320.5], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
    nine = intrinsics_from_string("500 0 320 0 510 240 0 0 1")
    np.testing.assert_allclose(nine, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_allclose(intrinsics_from_array(2 * K), K)  # homogeneous scale removed
    for bad in ["", "a,b,c,d", "500,500,320", "1,2,3,4,5", "-500,500,320,240", "500,0,320,240", "nan,500,320,240"]:
        with pytest.raises(ImpError):
            intrinsics_from_string(bad)
    for bad in [np.eye(2), [[500, 0, 320], [3, 500, 240], [0, 0, 1]], [[500, 0, 320], [0, 500, 240], [0, 0, 0]]]:
        with pytest.raises(ImpError):
            intrinsics_from_array(bad)


# --------------------------------------------------------------------------------------
# Homographies
# --------------------------------------------------------------------------------------


def test_warp_points_and_corner_error_by_hand():
    H = np.array([[2.0, 0.0, 10.0], [0.0, 2.0, -5.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(warp_points(H, [[1.0, 1.0], [0.0, 3.0]]), [[12.0, -3.0], [10.0, 1.0]])
    np.testing.assert_allclose(warp_points(4 * H, [[1.0, 1.0]]), [[12.0, -3.0]])  # projective scale
    assert corner_error(H, H, 640, 480) == pytest.approx(0.0)
    # A (3, 4) px translation on top of the truth moves every corner by exactly 5 px.
    shift = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]])
    assert corner_error(shift @ H, H, 640, 480) == pytest.approx(5.0)
    assert corner_error(None, H, 640, 480) == math.inf
    assert corner_error(np.full((3, 3), np.nan), H, 640, 480) == math.inf


# --------------------------------------------------------------------------------------
# AUC
# --------------------------------------------------------------------------------------


def _superglue_pose_auc(errors, thresholds):
    """SuperGlue's reference implementation (utils.py), verbatim but for np.trapz."""
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(np.sum(0.5 * (r[1:] + r[:-1]) * np.diff(e)) / t)
    return aucs


def test_pose_auc_by_hand():
    # errors [1, 2, 3], threshold 5: the recall curve goes (0,0) (1,1/3) (2,2/3) (3,1) (5,1);
    # trapezoids 1/6 + 1/2 + 5/6 + 2 = 3.5, divided by 5: 0.7.
    # Threshold 2: (0,0) (1,1/3) (2,1/3), the error equal to 2 is NOT below it (SuperGlue's
    # searchsorted); area 1/6 + 1/3 = 1/2, divided by 2: 0.25. Threshold 1: area 0.
    assert pose_auc([3.0, 1.0, 2.0], [1, 2, 5]) == pytest.approx([0.0, 0.25, 0.7])
    # Failures stay in the denominator: [1, inf, nan] at 5 -> (0,0) (1,1/3) (5,1/3):
    # 1/6 + 4/3 = 1.5, divided by 5: 0.3.
    assert pose_auc([1.0, math.inf, math.nan], [5]) == pytest.approx([0.3])
    assert pose_auc([0.0, 0.0], [1]) == pytest.approx([1.0])
    assert pose_auc([], [5, 10]) == [0.0, 0.0]


def test_pose_auc_equals_superglue_reference():
    rng = np.random.default_rng(7)
    errors = np.r_[rng.exponential(8.0, 200), [np.inf] * 10]
    thresholds = [5, 10, 20]
    assert pose_auc(errors, thresholds) == pytest.approx(_superglue_pose_auc(errors, thresholds), abs=1e-15)
    aucs = pose_auc(errors, thresholds)
    assert all(0.0 <= a <= 1.0 for a in aucs) and aucs == sorted(aucs)


def test_torch_functions_opt_out_of_bf16_autocast():
    # Under autocast the matmuls would run in bf16 (8-bit mantissa), which destroys the
    # epipolar residuals of pixel coordinates; the functions switch it off.
    x0, x1 = (torch.tensor(a, dtype=torch.float32) for a in scene(30))
    ref_F = weighted_eight_point(x0, x1)
    ref_d = sampson_distance_torch(ref_F, x0, x1 + 1.0)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        F = weighted_eight_point(x0, x1)
        d = sampson_distance_torch(F, x0, x1 + 1.0)
        m = sampson_distance_matrix_torch(F, x0, x1 + 1.0)
        F_half = weighted_eight_point(x0.bfloat16(), x1.bfloat16())  # half inputs: promoted
    assert F.dtype == d.dtype == m.dtype == F_half.dtype == torch.float32
    torch.testing.assert_close(F, ref_F)
    torch.testing.assert_close(d, ref_d)
    torch.testing.assert_close(torch.diagonal(m), ref_d, rtol=1e-3, atol=1e-4)  # float32 summation order
    assert torch.isfinite(F_half).all()
