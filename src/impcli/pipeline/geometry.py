"""Two-view geometry between blocks and at the end: F always, E / R / t with intrinsics.

The one entry point of the pipeline (and of the evaluation's baselines) to the robust
estimators. With intrinsics, E comes first and F falls back to a direct estimate when E
fails, so a calibrated pair still gets its F. Without intrinsics a pinhole prior gives R and
t for the early-stop test only; those are never reported as the user's pose. The final
estimate (``final_geometry``, the one every method of an evaluation reports) is then checked
for degenerate configurations (``robust.degeneracy``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..geometry.epipolar import essential_from_pose, fundamental_from_essential, normalize_F, pixels_to_normalized
from ..geometry.pose import default_intrinsics
from ..robust import TwoViewGeometry, estimate_essential, estimate_fundamental
from ..robust.degeneracy import Degeneracy, diagnose
from ..robust.refine import refine_relative_pose
from .options import MatcherOptions

# The plain OpenCV estimate (final_estimator="opencv", issue 39): cv2.findEssentialMat with
# RANSAC on normalised points, 0.5 px over the mean focal length, OpenCV's default iterations.
PLAIN_THRESHOLD_PX = 0.5
PLAIN_CONFIDENCE = 0.99999
PLAIN_MAX_ITERS = 1000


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


def ransac_threshold_px(size0: tuple[int, int], size1: tuple[int, int], px: float,
                        reference: float = 640.0) -> float:
    """The estimator threshold in original pixels: ``px * max(w, h) / reference`` over both images.

    Keypoint localisation error is roughly constant at the resolution features are detected
    at, so in the coordinates handed to the estimator it grows with the image size. The
    reference, 1 px at 640 px, is SuperGlue's evaluation protocol; the final estimate passes
    the long side features were detected at (``detection_side``). (The one threshold scaler:
    the estimators in ``robust`` take pixels as given.)
    """
    return px * max(max(size0), max(size1)) / reference


def detection_side(size0: tuple[int, int], size1: tuple[int, int], resize: int | None) -> float:
    """The long side, in pixels, of the larger image as features saw it (images are never upscaled)."""
    side = max(max(size0), max(size1))
    return float(side if resize is None else min(side, resize))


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


def refined(geometry: TwoViewGeometry, x0: np.ndarray, x1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
            threshold_px: float) -> TwoViewGeometry:
    """The calibrated estimate with R, t refit on all its inliers (robust.refine), E and F rebuilt.

    The Cauchy scale is the estimator's threshold in normalised units, so inliers near the
    threshold pull less than well-fitting ones. The inlier mask stays the estimator's.
    """
    if geometry.R is None or geometry.t is None:
        return geometry
    inl = geometry.inliers
    focal = float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))
    n0 = pixels_to_normalized(np.asarray(x0, np.float64)[inl], K0)
    n1 = pixels_to_normalized(np.asarray(x1, np.float64)[inl], K1)
    R, t = refine_relative_pose(geometry.R, geometry.t, n0, n1, scale=threshold_px / focal)
    E = essential_from_pose(R, t)
    return replace(geometry, R=R, t=t, E=E, F=normalize_F(fundamental_from_essential(E, K0, K1)))


def estimate_pose(
    x0: np.ndarray,
    x1: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    K0: np.ndarray | None,
    K1: np.ndarray | None,
    threshold_px: float,
    confidence: float,
    fall_back_to_F: bool = True,
    refine: bool = False,
    method: str = "accurate",
    max_iters: int = 10000,
) -> PoseEstimate:
    """F by MAGSAC++ (and E, R, t when K0 and K1 are known); never raises on degenerate input.

    With intrinsics, a successful E gives everything (F derived from E, E's inliers), so F,
    E, R, t and the mask describe one model. When E fails and `fall_back_to_F`, F is
    estimated directly (E, R, t None; flag "essential_<reason>" says why E failed). The loop
    between blocks passes False: its estimates test convergence and gate pooling, which a
    pose-less F cannot do for the convergence test, and which the shipped figures were
    measured without. `refine` refits a calibrated pose on all its inliers (``refined``): the
    final estimate does, the loop's convergence tests do not. `method` and `max_iters` are
    the calibrated estimator's (``robust.estimate_essential``).
    """
    if (K0 is None) != (K1 is None):
        raise ValueError("give both K0 and K1, or neither")
    if K0 is not None and K1 is not None:
        geometry = estimate_essential(x0, x1, K0, K1, threshold_px=threshold_px, confidence=confidence,
                                      method=method, max_iters=max_iters)
        if refine:
            geometry = refined(geometry, x0, x1, K0, K1, threshold_px)
        if geometry.F is not None or not fall_back_to_F:
            return PoseEstimate(geometry, geometry.R, geometry.t, from_prior=False)
        fallback = estimate_fundamental(x0, x1, threshold_px=threshold_px, confidence=confidence)
        if fallback.F is not None:
            fallback.flag = f"essential_{geometry.flag}"
        return PoseEstimate(fallback, None, None, from_prior=False)
    geometry = estimate_fundamental(x0, x1, threshold_px=threshold_px, confidence=confidence)
    if geometry.F is None:
        return PoseEstimate(geometry, None, None, from_prior=True)
    R, t = _pose_from_prior(geometry, x0, x1, size0, size1)
    return PoseEstimate(geometry, R, t, from_prior=True)


def without_degeneracy(geometry: TwoViewGeometry, x0: np.ndarray, x1: np.ndarray, threshold_px: float,
                       K0: np.ndarray | None, K1: np.ndarray | None) -> tuple[TwoViewGeometry, Degeneracy | None]:
    """The geometry less what a degenerate configuration leaves undetermined, and why.

    Which fields go per case is documented in ``robust.degeneracy``. The inlier mask stays:
    the matches do agree with the fitted model, which just does not determine F or the pose.
    """
    degeneracy = diagnose(x0, x1, geometry, threshold_px, K0, K1)
    if degeneracy is None or not degeneracy.drops:
        return geometry, degeneracy
    changes: dict = {name: None for name in degeneracy.drops}
    if degeneracy.R is not None:
        changes["R"] = degeneracy.R
    return replace(geometry, **changes), degeneracy


@dataclass
class FinalGeometry:
    """The geometry a method reports for a pair, with the flags (and their reasons) it raised."""

    geometry: TwoViewGeometry
    flags: list[str] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)


def final_geometry(x0: np.ndarray, x1: np.ndarray, size0: tuple[int, int], size1: tuple[int, int],
                   K0: np.ndarray | None, K1: np.ndarray | None, options: MatcherOptions) -> FinalGeometry:
    """The reported geometry from a method's final matches: the same for IMP, EIMP and baselines.

    A robust estimate (``estimate_pose``; E falls back to a direct F) at
    `options.final_threshold` pixels of the working image, the refit when
    `options.refine_pose`, then the degeneracy check. `options.final_estimator` "opencv" takes
    the plain OpenCV RANSAC instead for the calibrated estimate (no refit), everything after
    unchanged. Flags: "degenerate:<case>" (with its reason), "no_geometry[:<why>]", or
    "essential_<why>" when F is the direct estimate.
    """
    threshold = ransac_threshold_px(size0, size1, options.final_threshold,
                                    reference=detection_side(size0, size1, options.resize))
    if options.final_estimator == "opencv" and K0 is not None:
        threshold = PLAIN_THRESHOLD_PX
        estimate = estimate_pose(x0, x1, size0, size1, K0, K1, threshold, PLAIN_CONFIDENCE,
                                 method="ransac", max_iters=PLAIN_MAX_ITERS)
    else:
        estimate = estimate_pose(x0, x1, size0, size1, K0, K1, threshold, options.ransac_confidence,
                                 refine=options.refine_pose)
    # A model can fit and determine nothing (the same image twice, a pure rotation): say so.
    geometry, degeneracy = without_degeneracy(estimate.geometry, x0, x1, threshold, K0, K1)
    final = FinalGeometry(geometry)
    if degeneracy is not None:
        flag = f"degenerate:{degeneracy.flag}"
        final.flags.append(flag)
        final.reasons[flag] = degeneracy.reason
    elif geometry.F is None:
        final.flags.append("no_geometry" if not geometry.flag else f"no_geometry:{geometry.flag}")
    elif geometry.flag:
        # "essential_<reason>": E failed, F is the direct estimate. (A degenerate pair says
        # why instead: its E fails because of the degeneracy.)
        final.flags.append(geometry.flag)
    return final
