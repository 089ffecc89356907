"""Robust two-view estimators (one module per backend; OpenCV is the default).

The pipeline reaches them through one entry point, ``pipeline.geometry.estimate_pose``.
"""

from .opencv import (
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

__all__ = [
    "DEGENERATE",
    "ESTIMATOR_FAILED",
    "INVALID_INPUT",
    "TOO_FEW_INLIERS",
    "TOO_FEW_MATCHES",
    "TwoViewGeometry",
    "estimate_essential",
    "estimate_fundamental",
    "estimate_homography",
]
