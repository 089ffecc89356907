"""Two-view geometry between blocks and at the end: F always, E / R / t with intrinsics.

Without intrinsics a pinhole prior gives R and t for the early-stop test only; those are
never reported as the user's pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.pose import default_intrinsics
from ..robust import TwoViewGeometry, estimate_essential, estimate_fundamental


@dataclass
class PoseEstimate:
    """A robust estimate plus the rotation / translation used to test convergence."""

    geometry: TwoViewGeometry
    R: np.ndarray | None  # for the convergence test (from K or the prior)
    t: np.ndarray | None
    from_prior: bool

    @property
    def ok(self) -> bool:
        return self.geometry.F is not None


def ransac_threshold_px(size0: tuple[int, int], size1: tuple[int, int], px_at_640: float) -> float:
    """The estimator threshold in original pixels: px_at_640 scaled with the larger image."""
    return px_at_640 * max(max(size0), max(size1)) / 640.0


def _pose_from_prior(geometry: TwoViewGeometry, x0, x1, size0, size1) -> tuple[np.ndarray | None, np.ndarray | None]:
    K0, K1 = default_intrinsics(*size0), default_intrinsics(*size1)
    E = K1.T @ geometry.F @ K0
    inl = geometry.inliers
    if inl.sum() < 5:
        return None, None
    n0 = cv2.undistortPoints(x0[inl].reshape(-1, 1, 2).astype(np.float64), K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(x1[inl].reshape(-1, 1, 2).astype(np.float64), K1, None).reshape(-1, 2)
    try:
        _, R, t, _ = cv2.recoverPose(E, n0, n1, np.eye(3))
    except cv2.error:
        return None, None
    return R, t.ravel()


def estimate_pose(
    x0: np.ndarray,
    x1: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    K0: np.ndarray | None,
    K1: np.ndarray | None,
    threshold_px: float,
    confidence: float,
) -> PoseEstimate:
    """F by MAGSAC++ (and E, R, t when K0 and K1 are known); never raises on degenerate input."""
    if K0 is not None and K1 is not None:
        geometry = estimate_essential(x0, x1, K0, K1, threshold_px=threshold_px, confidence=confidence)
        return PoseEstimate(geometry, geometry.R, geometry.t, from_prior=False)
    geometry = estimate_fundamental(x0, x1, threshold_px=threshold_px, confidence=confidence)
    if geometry.F is None:
        return PoseEstimate(geometry, None, None, from_prior=True)
    R, t = _pose_from_prior(geometry, x0, x1, size0, size1)
    return PoseEstimate(geometry, R, t, from_prior=True)
