"""Degenerate two-view configurations: when a robust estimate fits but determines nothing.

A robust estimator returns a model whenever the inliers are consistent with one, even when
the configuration leaves the model undetermined. Four cases are told apart here, each with a
flag and a sentence for the user:

* ``zero_baseline``: the inliers do not move (the same image twice, or no camera motion).
  Every F = [e]x fits, E's translation is undefined. F, E, R, t are dropped.
* ``pure_rotation``: with intrinsics, the inliers follow x1 ~ K1 R K0^-1 x0 without any
  parallax, so the translation t (and E, F) are noise. R is kept (read off the homography
  when E failed, as it does on a pure rotation); E, t, F are dropped.
* ``planar``: with intrinsics, a homography explains E's inliers but rotation alone does not:
  every inlier lies on one plane. E is still determined up to the plane's two-fold
  ambiguity, so the estimate is kept and only flagged.
* ``rank_one_F``: F's second singular value vanishes; its epipolar lines all coincide, so it
  is no fundamental matrix. Judged on the F of Hartley-normalised inliers: in pixels every
  sound F looks nearly rank 1. F is dropped.
* ``homography``: without intrinsics, a homography explains F's inliers as well as F does:
  a pure rotation or a planar scene (an image against its 180-degree rotation, say), which
  pixels alone cannot tell apart. F is one of a family that fits equally well, but a planar
  scene (a facade) is common and its matches and inliers are right, so F is kept and only
  flagged.

The inlier mask is always kept: the matches do agree with the fitted model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .opencv import TwoViewGeometry, estimate_homography

ZERO_BASELINE = "zero_baseline"
RANK_ONE_F = "rank_one_F"
PURE_ROTATION = "pure_rotation"
HOMOGRAPHY = "homography"
PLANAR = "planar"

#: s2 / s1 of the normalised F (see _normalized_F) below this: a rank-1 matrix up to rounding
#: and noise.
RANK_RATIO = 1e-3
#: The share of the inliers a homography (or the rotation alone) must explain. High, because
#: a real scene has most matches on a few planes; only near-total agreement is degenerate.
EXPLAINED = 0.95
#: Minimum number of inliers for these tests to mean anything.
MIN_INLIERS = 8


@dataclass(frozen=True)
class Degeneracy:
    """Why a fitted model determines nothing: a flag, a sentence, the fields to drop, and
    the rotation of a pure rotation when it had to be read off the homography (E failed)."""

    flag: str
    reason: str
    drops: tuple[str, ...]
    R: np.ndarray | None = None


def _transfer_error(H: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """|x1 - H x0| in pixels of image 1 (inf where H sends a point to infinity)."""
    h = np.c_[x0, np.ones(len(x0))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = h[:, :2] / h[:, 2:3]
    err = np.linalg.norm(proj - x1, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def _hartley(points: np.ndarray) -> np.ndarray:
    """The similarity that moves points to their centroid and a mean distance of sqrt(2)."""
    centre = points.mean(0)
    spread = float(np.linalg.norm(points - centre, axis=1).mean()) or 1.0
    k = np.sqrt(2.0) / spread
    return np.array([[k, 0.0, -k * centre[0]], [0.0, k, -k * centre[1]], [0.0, 0.0, 1.0]])


def _normalized_F(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """F for Hartley-normalised coordinates of its inliers.

    In pixels the singular values of F are scaled by the image size squared: a sound F of a
    1000 px pair has s2 / s1 around 1e-4 to 1e-6. Only after normalisation does a small ratio
    mean that the epipolar lines coincide (0.2 to 0.95 for real pairs; ~1e-6 for an image
    against its 180-degree rotation).
    """
    T0, T1 = _hartley(p0), _hartley(p1)
    return np.linalg.inv(T1).T @ np.asarray(F, np.float64) @ np.linalg.inv(T0)


def _rotation_of(H: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """The rotation nearest K1^-1 H K0 (a pure rotation's homography is K1 R K0^-1)."""
    M = np.linalg.inv(K1) @ H @ K0
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    return R if np.linalg.det(R) > 0 else -R


def diagnose(x0: np.ndarray, x1: np.ndarray, geometry: TwoViewGeometry, threshold_px: float,
             K0: np.ndarray | None = None, K1: np.ndarray | None = None) -> Degeneracy | None:
    """The degeneracy of `geometry` fitted to matched pixels x0, x1 (M, 2), or None.

    threshold_px: the estimator's threshold; displacements and transfer errors are judged
    against it (twice it for the 2D transfer errors, as the epipolar distance is 1D).
    """
    if geometry.F is None or geometry.num_inliers < MIN_INLIERS:
        return None
    inl = geometry.inliers
    p0 = np.asarray(x0, np.float64)[inl]
    p1 = np.asarray(x1, np.float64)[inl]
    shift = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
    if shift <= threshold_px:
        return Degeneracy(ZERO_BASELINE, f"the inliers barely move (median {shift:.2f} px): the same image twice "
                                         "or no camera motion, so F and the pose are undetermined", ("F", "E", "R", "t"))
    limit = 2.0 * threshold_px
    homography = estimate_homography(p0, p1, threshold_px=limit)
    explained = 0.0
    if homography.H is not None:
        explained = float(np.mean(_transfer_error(homography.H, p0, p1) <= limit))
    calibrated = K0 is not None and K1 is not None
    if explained >= EXPLAINED and calibrated and homography.H is not None:
        K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
        R = geometry.R if geometry.R is not None else _rotation_of(homography.H, K0, K1)
        rotated = float(np.mean(_transfer_error(K1 @ R @ np.linalg.inv(K0), p0, p1) <= limit))
        if rotated >= EXPLAINED:
            return Degeneracy(PURE_ROTATION, f"the rotation alone explains {100 * rotated:.0f}% of the inliers "
                                             "(no parallax), so the translation is undetermined",
                              ("F", "E", "t"), R=None if geometry.R is not None else R)
        if geometry.E is not None:
            return Degeneracy(PLANAR, f"a homography explains {100 * explained:.0f}% of the inliers: they lie on "
                                      "one plane, and E may be the plane's mirror solution", ())
    if geometry.E is None:
        s = np.linalg.svd(_normalized_F(geometry.F, p0, p1), compute_uv=False)
        if s[1] <= RANK_RATIO * s[0]:
            return Degeneracy(RANK_ONE_F, f"F is nearly rank 1 (s2/s1 = {s[1] / s[0]:.1e}): all its epipolar lines "
                                          "coincide", ("F",))
    if explained >= EXPLAINED:
        return Degeneracy(HOMOGRAPHY, f"a homography explains {100 * explained:.0f}% of the inliers (pure rotation "
                                      "or a planar scene): F is one of a family that fits them equally well", ())
    return None
