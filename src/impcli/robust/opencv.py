"""Robust two-view estimation with OpenCV (USAC: MAGSAC++, GC-RANSAC; classic RANSAC).

Every estimator takes matched pixels x0, x1 (M, 2), never raises on bad geometry and
returns a ``TwoViewGeometry``: the model (or None), the estimator's OWN inlier mask, and a
short ``flag`` saying why a model is missing. OpenCV 5 raises ``cv2.error`` on some
degenerate inputs (e.g. a solvePoly assertion) and silently returns models for others
(collinear points, NaN coordinates), so both are screened here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.epipolar import essential_from_pose, fundamental_from_essential, normalize_F, pixels_to_normalized

# Flags (why a model is missing).
TOO_FEW_MATCHES = "too_few_matches"
INVALID_INPUT = "invalid_input"  # NaN / inf coordinates
DEGENERATE = "degenerate"  # all points (nearly) collinear or coincident
ESTIMATOR_FAILED = "estimator_failed"  # OpenCV raised, returned nothing or a non-finite model
TOO_FEW_INLIERS = "too_few_inliers"

_METHODS = {
    "magsac": cv2.USAC_MAGSAC,  # MAGSAC++
    "accurate": cv2.USAC_ACCURATE,  # GC-RANSAC with least-squares polishing
    "ransac": cv2.RANSAC,
}

# Minimal sample sizes; fewer matches cannot determine the model.
MIN_MATCHES_F = 8
MIN_MATCHES_E = 5
MIN_MATCHES_H = 4


@dataclass
class TwoViewGeometry:
    """A robust two-view estimate. Arrays are float64 numpy, or None where unknown.

    F: (3, 3) unit Frobenius norm, largest entry positive, x1^T F x0 = 0.
    E, R, t: E = [t]x R with |t| = 1, the pose X1 = R X0 + t (calibrated estimates only).
    H: (3, 3) with H[2, 2] = 1, x1 ~ H x0 (homography estimates only).
    inliers: (M,) bool, the estimator's mask (all False when there is no model).
    flag: None on success, else one of the module's flag strings.
    """

    inliers: np.ndarray
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    H: np.ndarray | None = None
    flag: str | None = None

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def inlier_ratio(self) -> float:
        """Inliers / matches (0 with no matches): the pose-confidence r used by EIMP."""
        return self.num_inliers / len(self.inliers) if len(self.inliers) else 0.0

    @property
    def has_pose(self) -> bool:
        return self.R is not None and self.t is not None


def _failure(num: int, flag: str) -> TwoViewGeometry:
    return TwoViewGeometry(inliers=np.zeros(num, dtype=bool), flag=flag)


def _as_points(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2))


def _screen(x0: np.ndarray, x1: np.ndarray, minimum: int) -> str | None:
    """The flag for inputs that must not reach OpenCV, or None."""
    if len(x0) != len(x1):
        raise ValueError(f"x0 and x1 must have the same length, got {len(x0)} and {len(x1)}")
    if len(x0) < minimum:
        return TOO_FEW_MATCHES
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(x1))):
        return INVALID_INPUT
    if _collinear(x0) or _collinear(x1):
        return DEGENERATE
    return None


def _collinear(x: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """True when all points lie within rel_tol * spread of one line (or coincide).

    Such a configuration leaves F (and E, H) undetermined, yet OpenCV returns a model with
    every point an inlier. The tolerance is far above float32 rounding of keypoint
    coordinates and far below any real scatter (1e-3 px for a 1000 px spread).
    """
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return bool(s[0] == 0.0 or s[1] <= rel_tol * s[0])


def _first_solution(M: np.ndarray | None) -> np.ndarray | None:
    """OpenCV returns None, one 3x3, or several solutions stacked as (3k, 3): take the first."""
    if M is None:
        return None
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[1] != 3 or M.shape[0] < 3 or M.shape[0] % 3:
        return None
    M = M[:3]
    return M if np.all(np.isfinite(M)) and np.any(M != 0) else None


def _mask(mask: np.ndarray | None, num: int) -> np.ndarray:
    if mask is None:
        return np.zeros(num, dtype=bool)
    mask = np.asarray(mask).ravel().astype(bool)
    return mask if len(mask) == num else np.zeros(num, dtype=bool)


def _method(name: str) -> int:
    try:
        return _METHODS[name]
    except KeyError:
        raise ValueError(f"unknown robust method {name!r}; choose from {sorted(_METHODS)}") from None


def estimate_fundamental(
    x0: np.ndarray,
    x1: np.ndarray,
    threshold_px: float = 1.0,
    confidence: float = 0.9999,
    max_iters: int = 10000,
    method: str = "magsac",
) -> TwoViewGeometry:
    """F from matched pixels with cv2.findFundamentalMat (default USAC MAGSAC++).

    threshold_px: the epipolar-distance threshold in the pixels of x0, x1 (the pipeline's
    scales with image size: ``pipeline.geometry.ransac_threshold_px``). Needs >= 8 matches and >= 8
    inliers; otherwise, or on degenerate input, F is None and ``flag`` says why.
    """
    x0, x1 = _as_points(x0), _as_points(x1)
    num = len(x0)
    flag = _screen(x0, x1, MIN_MATCHES_F)
    if flag is not None:
        return _failure(num, flag)
    try:
        found, mask = cv2.findFundamentalMat(x0, x1, _method(method), float(threshold_px), confidence, int(max_iters))
    except cv2.error:
        return _failure(num, ESTIMATOR_FAILED)
    F = _first_solution(found)
    if F is None:
        return _failure(num, ESTIMATOR_FAILED)
    inliers = _mask(mask, num)
    if np.count_nonzero(inliers) < MIN_MATCHES_F:
        return _failure(num, TOO_FEW_INLIERS)
    return TwoViewGeometry(inliers=inliers, F=normalize_F(F))


def estimate_essential(
    x0: np.ndarray,
    x1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    threshold_px: float = 1.0,
    confidence: float = 0.9999,
    max_iters: int = 10000,
    method: str = "accurate",
) -> TwoViewGeometry:
    """E, R, t (and F = K1^-T E K0^-1) from matched pixels and intrinsics.

    Points are normalised with K0, K1 (so the two cameras may differ) and the pixel
    threshold is divided by the mean focal length. After cv2.findEssentialMat,
    cv2.recoverPose picks the (R, t) with most points in front of both cameras.

    inliers = essential mask AND cheirality mask: a match behind a camera for the chosen
    pose contradicts it, and counting it would inflate the inlier ratio used for early
    stopping and EIMP pruning. E is rebuilt as [t]x R (|t| = 1), so E, R, t agree exactly.

    Default method "accurate" (GC-RANSAC with least-squares polishing), not "magsac": on
    OpenCV 5.1, USAC_MAGSAC for E returns an unpolished model. On synthetic scenes (300
    matches, 30-60 % outliers, 0.5-2 px noise, thresholds 1-2 px) it was worse in 7 of 8
    settings, the median of max(err_R, err_t) often twice that of "accurate", at the same speed.
    """
    x0, x1 = _as_points(x0), _as_points(x1)
    num = len(x0)
    flag = _screen(x0, x1, MIN_MATCHES_E)
    if flag is not None:
        return _failure(num, flag)
    K0 = np.asarray(K0, dtype=np.float64)
    K1 = np.asarray(K1, dtype=np.float64)
    n0, n1 = pixels_to_normalized(x0, K0), pixels_to_normalized(x1, K1)
    focal = float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))
    eye = np.eye(3)
    try:
        found, mask = cv2.findEssentialMat(
            n0, n1, eye, method=_method(method), prob=confidence, threshold=threshold_px / focal,
            maxIters=int(max_iters),
        )
        E = _first_solution(found)
        if E is None:
            return _failure(num, ESTIMATOR_FAILED)
        inliers = _mask(mask, num)
        if np.count_nonzero(inliers) < MIN_MATCHES_E:
            return _failure(num, TOO_FEW_INLIERS)
        _, R, t, pose_mask = cv2.recoverPose(E, n0, n1, eye, mask=inliers.astype(np.uint8).reshape(-1, 1))
    except cv2.error:
        return _failure(num, ESTIMATOR_FAILED)
    inliers &= _mask(pose_mask, num)
    if np.count_nonzero(inliers) < MIN_MATCHES_E:
        return _failure(num, TOO_FEW_INLIERS)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).ravel()
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or np.linalg.norm(t) == 0.0:
        return _failure(num, ESTIMATOR_FAILED)
    t = t / np.linalg.norm(t)
    E = essential_from_pose(R, t)
    F = normalize_F(fundamental_from_essential(E, K0, K1))
    return TwoViewGeometry(inliers=inliers, F=F, E=E, R=R, t=t)


def estimate_homography(
    x0: np.ndarray,
    x1: np.ndarray,
    threshold_px: float = 3.0,
    confidence: float = 0.9999,
    max_iters: int = 10000,
    method: str = "magsac",
) -> TwoViewGeometry:
    """H (x1 ~ H x0, H[2, 2] = 1) with cv2.findHomography (default USAC MAGSAC++); >= 4 matches.

    threshold_px: reprojection error in image 1, pixels.
    """
    x0, x1 = _as_points(x0), _as_points(x1)
    num = len(x0)
    flag = _screen(x0, x1, MIN_MATCHES_H)
    if flag is not None:
        return _failure(num, flag)
    try:
        found, mask = cv2.findHomography(
            x0, x1, _method(method), float(threshold_px), maxIters=int(max_iters), confidence=confidence
        )
    except cv2.error:
        return _failure(num, ESTIMATOR_FAILED)
    H = _first_solution(found)
    if H is None or abs(H[2, 2]) < 1e-12 * np.abs(H).max():
        return _failure(num, ESTIMATOR_FAILED)
    inliers = _mask(mask, num)
    if np.count_nonzero(inliers) < MIN_MATCHES_H:
        return _failure(num, TOO_FEW_INLIERS)
    return TwoViewGeometry(inliers=inliers, H=H / H[2, 2])
