"""Homographies: warping points and the HPatches corner error.

H maps image-0 pixels to image-1 pixels, ``x1 ~ H x0`` (the convention of the pairs files).
"""

from __future__ import annotations

import numpy as np


def warp_points(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply H to points (N, 2) -> (N, 2). A point mapped to the line at infinity becomes inf/NaN."""
    H = np.asarray(H, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    xh = np.concatenate([x, np.ones((len(x), 1))], axis=1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return xh[:, :2] / xh[:, 2:]


def image_corners(width: int, height: int) -> np.ndarray:
    """The four corner pixel centres (4, 2), as in SuperPoint's and LoFTR's HPatches evaluation."""
    return np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, width: int, height: int) -> float:
    """Mean distance (pixels, in image 1) between the image-0 corners warped by H_est and by H_gt.

    ``width``, ``height`` are those of image 0. A missing or degenerate estimate (None, not
    finite, corners sent to infinity) gives inf, which the AUC counts as a failure.
    """
    if H_est is None:
        return float("inf")
    H_est = np.asarray(H_est, dtype=np.float64)
    if H_est.shape != (3, 3) or not np.all(np.isfinite(H_est)):
        return float("inf")
    corners = image_corners(width, height)
    error = np.linalg.norm(warp_points(H_est, corners) - warp_points(H_gt, corners), axis=1)
    mean = float(np.mean(error))
    return mean if np.isfinite(mean) else float("inf")
