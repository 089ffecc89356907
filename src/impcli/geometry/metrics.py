"""Accuracy summaries shared by pose and homography evaluation."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def pose_auc(errors: Iterable[float], thresholds: Sequence[float]) -> list[float]:
    """Exact area under the recall-vs-error curve up to each threshold, divided by it.

    SuperGlue's evaluation: sort the errors, recall after the k-th is k / n, integrate the
    piecewise-linear curve from (0, 0) with the trapezoid rule up to the threshold (the
    curve is held flat from the last error below it). NaN and inf count as failures: they
    stay in n but never enter the curve. Serves pose AUC (degrees; error = max(err_R,
    err_t)) and homography AUC (corner error, pixels). Returns floats in [0, 1]; all zeros
    when there are no errors.
    """
    errors = np.asarray(list(errors), dtype=np.float64).ravel()
    n = len(errors)
    if n == 0:
        return [0.0 for _ in thresholds]
    errors = np.where(np.isnan(errors), np.inf, errors)
    errors = np.sort(errors)
    recall = np.arange(1, n + 1) / n
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        if not t > 0:
            raise ValueError(f"AUC thresholds must be positive, got {t}")
        last = int(np.searchsorted(errors, t))
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [t]])
        area = float(np.sum(0.5 * (r[1:] + r[:-1]) * np.diff(e)))
        aucs.append(area / t)
    return aucs
