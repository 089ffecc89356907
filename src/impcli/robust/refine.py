"""A final fit of the relative pose on all inliers: Levenberg-Marquardt on Sampson errors.

RANSAC-type estimators return the model of their best minimal sample, polished (at most) on
that sample's consensus by a linear fit. The pose a user receives should instead be the
one that best explains every inlier: here the 5 degrees of freedom of (R, t) (a rotation
update and a move of t on the unit sphere) minimise a robust (Cauchy) sum of squared
Sampson errors, in normalised image coordinates so that the two cameras may differ.
"""

from __future__ import annotations

import numpy as np

from ..geometry.epipolar import essential_from_pose, skew

MIN_POINTS = 6  # five unknowns: at least one residual to spare


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of the axis-angle vector w (Rodrigues' formula)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3) + skew(w)
    K = skew(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """Two unit vectors (3, 2) orthogonal to the unit vector t and to each other."""
    helper = np.eye(3)[int(np.argmin(np.abs(t)))]
    b0 = np.cross(t, helper)
    b0 /= np.linalg.norm(b0)
    return np.stack([b0, np.cross(t, b0)], axis=1)


def sampson_residuals(E: np.ndarray, n0: np.ndarray, n1: np.ndarray) -> np.ndarray:
    """Signed Sampson residuals (x1^T E x0 / gradient norm) of normalised points, (M,)."""
    h0 = np.column_stack([n0, np.ones(len(n0))])
    h1 = np.column_stack([n1, np.ones(len(n1))])
    Ex0 = h0 @ E.T
    Etx1 = h1 @ E
    num = np.sum(h1 * Ex0, axis=1)
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def _update(R: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R_new = rotation_exp(delta[:3]) @ R
    t_new = t + tangent_basis(t) @ delta[3:]
    return R_new, t_new / np.linalg.norm(t_new)


def _cost(r: np.ndarray, scale: float) -> float:
    return float(np.sum(np.log1p((r / scale) ** 2)))


def refine_relative_pose(R: np.ndarray, t: np.ndarray, n0: np.ndarray, n1: np.ndarray, scale: float,
                         iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) refined on the matches n0 <-> n1 (normalised coordinates, X1 = R X0 + t).

    scale: the Cauchy loss scale in normalised units (the inlier threshold over the focal
    length), so that a few gross outliers among the inliers pull little. Returns the input
    pose when there are fewer than MIN_POINTS matches or no step lowers the cost; the
    returned t has unit norm.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).ravel()
    t = t / np.linalg.norm(t)
    n0 = np.asarray(n0, dtype=np.float64).reshape(-1, 2)
    n1 = np.asarray(n1, dtype=np.float64).reshape(-1, 2)
    if len(n0) < MIN_POINTS or not scale > 0:
        return R, t
    r = sampson_residuals(essential_from_pose(R, t), n0, n1)
    cost = _cost(r, scale)
    damping = 1e-3
    step = 1e-7
    for _ in range(iterations):
        # IRLS weights of the Cauchy loss, then a damped Gauss-Newton step on the weighted
        # residuals; the 5-column Jacobian by forward differences is cheap next to RANSAC.
        w = 1.0 / (1.0 + (r / scale) ** 2)
        J = np.empty((len(r), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = step
            J[:, k] = (sampson_residuals(essential_from_pose(*_update(R, t, d)), n0, n1) - r) / step
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        improved = False
        while damping < 1e8:
            delta = -np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), g)
            R_new, t_new = _update(R, t, delta)
            r_new = sampson_residuals(essential_from_pose(R_new, t_new), n0, n1)
            cost_new = _cost(r_new, scale)
            if cost_new < cost:
                R, t, r = R_new, t_new, r_new
                converged = cost - cost_new < 1e-10 * max(cost, 1e-300)
                cost = cost_new
                damping = max(damping / 10.0, 1e-9)
                improved = True
                break
            damping *= 10.0
        if not improved or converged:
            break
    return R, t
