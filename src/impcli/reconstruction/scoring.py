"""Scoring a reconstruction against ground-truth cameras: pure functions on poses and centres.

Poses are world-to-camera, X_cam = R X_world + t, keyed by image name; the camera centre is
C = -R^T t. Three scores, as in the Image Matching Challenge and the Strecha benchmark:

- relative-pose errors over every pair of ground-truth images: the larger of the rotation
  and translation-direction angle errors (degrees), infinite when either image is not
  registered (a camera the method lost cannot be right);
- their AUC at 1 / 2 / 5 degrees and the IMC-style mean accuracy over 1..10 degrees;
- camera-centre errors after the similarity (Umeyama) that best aligns the estimated centres
  to the ground truth, in ground-truth units.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry.metrics import pose_auc
from ..geometry.pose import angle_error_rotation, angle_error_translation

#: Thresholds (degrees) of the relative-pose AUC reported for reconstructions.
AUC_THRESHOLDS_DEG = (1.0, 2.0, 5.0)
#: Thresholds (degrees) of the IMC-style mean average accuracy.
MAA_THRESHOLDS_DEG = tuple(float(t) for t in range(1, 11))


@dataclass(frozen=True)
class CameraPose:
    """A world-to-camera pose: X_cam = R X_world + t."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in world coordinates, -R^T t."""
        return -np.asarray(self.R, np.float64).T @ np.asarray(self.t, np.float64).reshape(3)


def relative_pose(pose0: CameraPose, pose1: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of camera 1 relative to camera 0: X1 = R X0 + t."""
    R0, R1 = np.asarray(pose0.R, np.float64), np.asarray(pose1.R, np.float64)
    R = R1 @ R0.T
    return R, np.asarray(pose1.t, np.float64).reshape(3) - R @ np.asarray(pose0.t, np.float64).reshape(3)


def relative_pose_errors(estimated: Mapping[str, CameraPose], truth: Mapping[str, CameraPose]) -> dict[tuple[str, str], float]:
    """max(rotation error, translation-direction error) in degrees for every pair of
    ground-truth images (sorted names); inf where either image has no estimate."""
    errors: dict[tuple[str, str], float] = {}
    for name0, name1 in itertools.combinations(sorted(truth), 2):
        if name0 not in estimated or name1 not in estimated:
            errors[(name0, name1)] = math.inf
            continue
        R_gt, t_gt = relative_pose(truth[name0], truth[name1])
        R, t = relative_pose(estimated[name0], estimated[name1])
        err = max(angle_error_rotation(R, R_gt), angle_error_translation(t, t_gt))
        errors[(name0, name1)] = math.inf if math.isnan(err) else err
    return errors


def relative_pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS_DEG) -> list[float]:
    """The pose AUC of the project (geometry.metrics.pose_auc) at each threshold, in [0, 1]."""
    return pose_auc(errors, thresholds)


def mean_average_accuracy(errors: Sequence[float], thresholds: Sequence[float] = MAA_THRESHOLDS_DEG) -> float:
    """IMC's mAA: the fraction of errors below each threshold, averaged over the thresholds."""
    values = np.asarray(list(errors), np.float64)
    if values.size == 0:
        return 0.0
    values = np.where(np.isnan(values), np.inf, values)
    return float(np.mean([np.mean(values < t) for t in thresholds]))


@dataclass(frozen=True)
class Similarity:
    """x -> scale * R x + t."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.R.T + self.t


def umeyama(source: np.ndarray, target: np.ndarray) -> Similarity:
    """The similarity minimising sum |target - (s R source + t)|^2 (Umeyama 1991).

    Needs at least three points that are not collinear; raises ValueError otherwise.
    """
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"expected two (N, 3) arrays of the same shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"a similarity needs at least 3 points, got {len(src)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    variance = float(np.mean(np.sum(src_c**2, axis=1)))
    covariance = dst_c.T @ src_c / len(src)
    U, singular, Vt = np.linalg.svd(covariance)
    if variance <= 0 or np.sum(singular > 1e-12 * max(singular[0], 1e-300)) < 2:
        raise ValueError("the points are collinear or coincide: no unique similarity")
    # Reflection guard: the closest rotation, not the closest orthogonal matrix.
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(singular) @ D)) / variance
    return Similarity(scale, R, mu_dst - scale * R @ mu_src)


def camera_centre_errors(estimated: Mapping[str, CameraPose], truth: Mapping[str, CameraPose]) -> dict[str, float]:
    """Distance of each registered camera's centre to the truth after aligning the estimated
    centres to the true ones by a similarity; empty when fewer than 3 cameras are shared."""
    names = sorted(set(estimated) & set(truth))
    if len(names) < 3:
        return {}
    est = np.array([estimated[n].centre for n in names])
    gt = np.array([truth[n].centre for n in names])
    try:
        aligned = umeyama(est, gt).apply(est)
    except ValueError:
        return {}
    return {name: float(d) for name, d in zip(names, np.linalg.norm(aligned - gt, axis=1))}


@dataclass(frozen=True)
class ReconstructionScore:
    """The scores of one reconstruction; AUCs and mAA in [0, 1], centre error in GT units."""

    images: int
    registered: int
    auc: tuple[float, ...]
    maa: float
    median_centre_error: float
    pair_errors: dict[tuple[str, str], float]

    def to_dict(self) -> dict:
        return {
            "images": self.images, "registered": self.registered,
            "auc": dict(zip([f"{t:g}" for t in AUC_THRESHOLDS_DEG], self.auc)), "maa": self.maa,
            "median_centre_error": None if math.isinf(self.median_centre_error) else self.median_centre_error,
        }


def score_reconstruction(estimated: Mapping[str, CameraPose], truth: Mapping[str, CameraPose]) -> ReconstructionScore:
    """All scores of estimated poses against the truth (estimates of unknown images ignored).

    The median centre error is inf when fewer than three cameras could be aligned.
    """
    estimated = {name: pose for name, pose in estimated.items() if name in truth}
    errors = relative_pose_errors(estimated, truth)
    centres = camera_centre_errors(estimated, truth)
    return ReconstructionScore(
        images=len(truth), registered=len(estimated),
        auc=tuple(relative_pose_auc(list(errors.values()))),
        maa=mean_average_accuracy(list(errors.values())),
        median_centre_error=float(np.median(list(centres.values()))) if centres else math.inf,
        pair_errors=errors,
    )
