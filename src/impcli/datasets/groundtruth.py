"""Ground-truth correspondences between two keypoint sets from depth maps and a relative pose.

Each keypoint is lifted to 3D with its depth, moved into the other camera and projected.
A projection counts only if the surface is really seen there (the other depth map agrees,
so the point is not occluded). Keypoints that are mutual nearest neighbours of each other's
projections, within ``match_px`` in both directions, are matches; a keypoint whose
projection has no keypoint within ``unmatched_px`` (or that leaves the view, or is hidden)
is unmatched; everything in between is ignored by the training loss.

Depth is interpolated as inverse depth, which is exactly affine in pixel coordinates on a
plane, and only where the 3x3 neighbourhood lies on one smooth surface: at depth
discontinuities neither neighbour's depth can be trusted, so such keypoints are ignored.
"""

from __future__ import annotations

import numpy as np

#: Second differences of inverse depth above this fraction of the inverse depth mark a
#: discontinuity (an occlusion edge or a crease); on one plane they are exactly zero.
DISCONTINUITY_TOL = 0.02
#: Relative depth tolerance of the visibility test.
VISIBILITY_TOL = 0.03


def interpolate_depth(depth: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth at sub-pixel points, and whether it is reliable.

    Returns (depth (N,) float64, valid (N,) bool). Valid means inside the image with a 3x3
    neighbourhood of valid, locally planar depth around the nearest pixel.
    """
    h, w = depth.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    n = len(xy)
    out = np.zeros(n, np.float64)
    finite = np.all(np.isfinite(xy), axis=1)
    xi = np.where(finite, np.round(xy[:, 0]), -10).astype(np.int64)
    yi = np.where(finite, np.round(xy[:, 1]), -10).astype(np.int64)
    valid = (xi >= 1) & (xi <= w - 2) & (yi >= 1) & (yi <= h - 2)
    if not valid.any():
        return out, valid
    idx = np.nonzero(valid)[0]
    xc, yc = xi[idx], yi[idx]
    offs = np.arange(-1, 2)
    patch = depth[(yc[:, None, None] + offs[None, :, None]), (xc[:, None, None] + offs[None, None, :])].astype(np.float64)
    ok = np.all(np.isfinite(patch) & (patch > 0), axis=(1, 2))
    inv = np.where(patch > 0, 1.0 / np.where(patch > 0, patch, 1.0), 0.0)
    centre = inv[:, 1, 1]
    d2x = np.abs(inv[:, :, 0] + inv[:, :, 2] - 2 * inv[:, :, 1]).max(axis=1)
    d2y = np.abs(inv[:, 0, :] + inv[:, 2, :] - 2 * inv[:, 1, :]).max(axis=1)
    ok &= np.maximum(d2x, d2y) <= DISCONTINUITY_TOL * centre
    # Bilinear inverse depth inside the 3x3 patch (the 2x2 cell around xy is part of it).
    fx = np.clip(xy[idx, 0] - (xc - 1), 0.0, 2.0)
    fy = np.clip(xy[idx, 1] - (yc - 1), 0.0, 2.0)
    x0 = np.minimum(np.floor(fx).astype(np.int64), 1)
    y0 = np.minimum(np.floor(fy).astype(np.int64), 1)
    ax, ay = fx - x0, fy - y0
    r = np.arange(len(idx))
    v = ((1 - ay) * ((1 - ax) * inv[r, y0, x0] + ax * inv[r, y0, x0 + 1])
         + ay * ((1 - ax) * inv[r, y0 + 1, x0] + ax * inv[r, y0 + 1, x0 + 1]))
    ok &= v > 0
    out[idx[ok]] = 1.0 / v[ok]
    valid[idx[~ok]] = False
    return out, valid


def _project(kpts: np.ndarray, depth_src: np.ndarray, depth_dst: np.ndarray, K_src: np.ndarray,
             K_dst: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project keypoints of the source view into the destination view.

    Returns (xy (N, 2) projections, visible (N,) bool, hidden (N,) bool). Hidden means the
    point surely has no counterpart: behind the camera, outside the image or occluded.
    Points that are neither (unreliable depth anywhere) are to be ignored.
    """
    h, w = depth_dst.shape
    z, reliable = interpolate_depth(depth_src, kpts)
    ones = np.ones((len(kpts), 1))
    rays = np.concatenate([np.asarray(kpts, np.float64), ones], axis=1) @ np.linalg.inv(K_src).T
    X = rays * z[:, None] @ R.T + t
    in_front = X[:, 2] > 1e-9
    p = X @ K_dst.T
    xy = p[:, :2] / np.where(in_front, p[:, 2], 1.0)[:, None]
    xy[~(reliable & in_front)] = np.nan
    inside = reliable & in_front & (xy[:, 0] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= h - 0.5)
    outside = reliable & ~inside
    # Visibility against the destination depth: the four pixels around the projection.
    visible = np.zeros(len(kpts), bool)
    occluded = np.zeros(len(kpts), bool)
    idx = np.nonzero(inside)[0]
    if len(idx):
        x0 = np.clip(np.floor(xy[idx, 0]).astype(np.int64), 0, w - 2)
        y0 = np.clip(np.floor(xy[idx, 1]).astype(np.int64), 0, h - 2)
        cell = np.stack([depth_dst[y0, x0], depth_dst[y0, x0 + 1], depth_dst[y0 + 1, x0], depth_dst[y0 + 1, x0 + 1]], 1)
        cell = cell.astype(np.float64)
        zp = X[idx, 2][:, None]
        has = cell > 0
        agree = has & (np.abs(cell - zp) <= VISIBILITY_TOL * zp)
        closer = has & (cell < zp * (1 - VISIBILITY_TOL))
        visible[idx] = agree.any(axis=1)
        occluded[idx] = ~agree.any(axis=1) & closer.all(axis=1)
    return xy, visible, outside | occluded


def ground_truth_matches(kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray, depth1: np.ndarray,
                         K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray,
                         match_px: float = 3.0, unmatched_px: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one ground-truth matches between keypoints of two views.

    kpts0 (N0, 2), kpts1 (N1, 2): pixel coordinates (pixel centres at integers).
    depth0, depth1: z-depth maps, 0 (or inf/nan) where unknown. (R, t): T_0to1.
    Returns (matches (M, 2) int64 indices into kpts0/kpts1, unmatched0 (N0,) bool,
    unmatched1 (N1,) bool). Matched, unmatched and ignored keypoints are disjoint.
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    depth0 = np.nan_to_num(np.asarray(depth0, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth1 = np.nan_to_num(np.asarray(depth1, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    n0, n1 = len(kpts0), len(kpts1)
    if n0 == 0 or n1 == 0:
        return np.zeros((0, 2), np.int64), np.zeros(n0, bool), np.zeros(n1, bool)

    p01, vis0, hidden0 = _project(kpts0, depth0, depth1, K0, K1, R, t)
    p10, vis1, hidden1 = _project(kpts1, depth1, depth0, K1, K0, R.T, -R.T @ t)

    # d01[i, j]: squared distance of keypoint j (view 1) to the projection of i; d10 likewise.
    d01 = _squared_distances(p01, kpts1, vis0)
    d10 = _squared_distances(p10, kpts0, vis1).T
    cost = np.maximum(d01, d10)

    matches = np.zeros((0, 2), np.int64)
    if np.isfinite(cost).any():
        j_of_i = np.argmin(cost, axis=1)
        i_of_j = np.argmin(cost, axis=0)
        i = np.arange(n0)
        mutual = i_of_j[j_of_i] == i
        good = mutual & (cost[i, j_of_i] <= match_px**2)
        matches = np.stack([i[good], j_of_i[good]], axis=1)

    matched0 = np.zeros(n0, bool)
    matched1 = np.zeros(n1, bool)
    matched0[matches[:, 0]] = True
    matched1[matches[:, 1]] = True
    # Unmatched only when no keypoint of the other view is close in EITHER direction:
    # a near miss (within unmatched_px) may be a true match the detector shifted.
    near0 = np.minimum(d01.min(axis=1), d10.min(axis=1)) <= unmatched_px**2
    near1 = np.minimum(d01.min(axis=0), d10.min(axis=0)) <= unmatched_px**2
    unmatched0 = ~matched0 & ~near0 & (vis0 | hidden0)
    unmatched1 = ~matched1 & ~near1 & (vis1 | hidden1)
    return matches, unmatched0, unmatched1


def _squared_distances(proj: np.ndarray, kpts: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(len(proj), len(kpts)) squared Euclidean distances, +inf for projections not visible."""
    d = np.full((len(proj), len(kpts)), np.inf)
    idx = np.nonzero(visible)[0]
    if len(idx):
        p = proj[idx]
        sq = (p * p).sum(axis=1)[:, None] + (kpts * kpts).sum(axis=1)[None, :] - 2.0 * (p @ kpts.T)
        d[idx] = np.maximum(sq, 0.0)
    return d
