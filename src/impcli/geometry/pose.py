"""Relative pose: angular errors, pose change between estimates, intrinsics.

Poses map camera-0 coordinates to camera-1 coordinates, X1 = R X0 + t, stored as a 4x4
``T_0to1`` in the pairs files. Angles are in degrees. The translation of a two-view
estimate is a direction known only up to sign, so translation errors fold the sign.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..errors import ImpError


def _rotation_angle(R: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix.

    atan2(sin, cos) rather than arccos((tr - 1) / 2): the same value, but accurate near 0
    degrees where arccos loses half the digits, which matters for sub-degree early stopping.
    """
    cos = (np.trace(R) - 1.0) / 2.0
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return math.degrees(math.atan2(sin, cos))


def _vector_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees, in [0, 180]) between two vectors; NaN when either is zero or not finite."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if not (np.isfinite(na) and np.isfinite(nb)) or na == 0.0 or nb == 0.0:
        return math.nan
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b))))


def angle_error_rotation(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle (degrees) of the rotation R_est^T R_gt taking one estimate to the other."""
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    return _rotation_angle(R_est.T @ R_gt)


def angle_error_translation(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle (degrees, in [0, 90]) between translation directions, sign folded:
    min(err, 180 - err), as SuperGlue's compute_pose_error. NaN if either t is zero."""
    err = _vector_angle(t_est, t_gt)
    return min(err, 180.0 - err) if not math.isnan(err) else math.nan


def pose_change(
    R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray
) -> tuple[float, float]:
    """(rotation change, translation-direction change) in degrees between two estimates.

    The translation sign is folded, so an estimate and its sign-flipped twin have change 0.
    Used for early stopping: stop when both are below theta_P.
    """
    return angle_error_rotation(R_a, R_b), angle_error_translation(t_a, t_b)


def pose_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 4x4 (or 3x4) rigid transform into R (3, 3) and t (3,)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"expected a 4x4 or 3x4 transform, got shape {T.shape}")
    return T[:3, :3].copy(), T[:3, 3].copy()


def relative_pose_error(T_0to1: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(err_R, err_t) in degrees of an estimate (R, t) against the ground truth T_0to1.

    Note the order: rotation first (SuperGlue's compute_pose_error returns (err_t, err_R)).
    The pose AUC uses max(err_R, err_t).
    """
    R_gt, t_gt = pose_from_T(T_0to1)
    return angle_error_rotation(R, R_gt), angle_error_translation(t, t_gt)


# --------------------------------------------------------------------------------------
# Intrinsics
# --------------------------------------------------------------------------------------


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """Pinhole prior for an uncalibrated image: focal 1.2 * max(w, h), principal point at the centre.

    The centre is ((w - 1) / 2, (h - 1) / 2) because the project puts pixel centres at
    integer coordinates (OpenCV's convention, see io.images).
    """
    if not (width > 0 and height > 0):
        raise ImpError(f"image size must be positive, got {width}x{height}")
    f = 1.2 * max(width, height)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def intrinsics_from_array(K: ArrayLike) -> np.ndarray:
    """Validate a 3x3 camera matrix (or 9 numbers, row-major) and return it as float64.

    Accepts [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; a matrix scaled so that
    K[2, 2] != 1 is rescaled. Raises ImpError otherwise.
    """
    try:
        K = np.array(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ImpError(f"intrinsics must be numbers: {exc}") from None
    if K.size != 9:
        raise ImpError(f"intrinsics must be a 3x3 matrix, got {K.size} values")
    K = K.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise ImpError("intrinsics contain NaN or infinity")
    if K[2, 2] == 0.0:
        raise ImpError("intrinsics: K[2, 2] must be non-zero")
    with np.errstate(over="ignore"):
        K = K / K[2, 2]
    if not np.all(np.isfinite(K)):  # a tiny K[2, 2] overflows the others
        raise ImpError("intrinsics: K[2, 2] is too small to divide by")
    # K[1, 0] is a pixel quantity (relative to the focal length); the last row, after the
    # division, must be 0 0 1 on its own scale.
    scale = max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
    if abs(K[1, 0]) > 1e-9 * scale or max(abs(K[2, 0]), abs(K[2, 1])) > 1e-9:
        raise ImpError("intrinsics must be upper triangular: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0  # exactly, below the tolerance
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ImpError(f"intrinsics: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    return K


#: A plausible camera: focal lengths of at least this many pixels (below, one pixel spans
#: more than 14 degrees of view) ...
MIN_FOCAL_PX = 4.0
#: ... fx / fy within this factor of each other (pixels are nearly square) ...
MAX_ASPECT = 10.0
#: ... a skew of at most this fraction of the focal length (real sensors have none) ...
MAX_SKEW = 0.1
#: ... and the principal point inside the image grown by this fraction of its size per side
#: (cropped or off-centre images move it, but not far outside).
PRINCIPAL_MARGIN = 0.5


def implausible_camera(K: np.ndarray, size: tuple[int, int]) -> str | None:
    """Why K (validated by intrinsics_from_array) cannot be the camera of a (width, height)
    image, or None. Catches units mix-ups (metres, normalised coordinates) and swapped values."""
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    width, height = size
    if min(fx, fy) < MIN_FOCAL_PX:
        return (f"focal length {min(fx, fy):g} px is below {MIN_FOCAL_PX:g} px "
                "(intrinsics are in pixels of the original image)")
    if max(fx, fy) > MAX_ASPECT * min(fx, fy):
        return f"fx = {fx:g} and fy = {fy:g} differ by more than {MAX_ASPECT:g}x"
    if abs(skew) > MAX_SKEW * max(fx, fy):
        return f"skew {skew:g} px is more than {MAX_SKEW:g} of the focal length {max(fx, fy):g} px"
    mx, my = PRINCIPAL_MARGIN * width, PRINCIPAL_MARGIN * height
    if not (-mx <= cx <= width - 1 + mx and -my <= cy <= height - 1 + my):
        return f"principal point ({cx:g}, {cy:g}) lies far outside the {width}x{height} image"
    return None


def intrinsics_from_string(text: str) -> np.ndarray:
    """Parse "fx,fy,cx,cy" (or nine comma/space-separated numbers, row-major K) into a 3x3 K."""
    parts = [p for p in text.replace(",", " ").split()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ImpError(f"intrinsics must be numbers 'fx,fy,cx,cy', got {text!r}") from None
    if len(values) == 4:
        fx, fy, cx, cy = values
        return intrinsics_from_array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if len(values) == 9:
        return intrinsics_from_array(values)
    raise ImpError(f"intrinsics need 4 numbers 'fx,fy,cx,cy' (or 9 for K), got {len(values)} in {text!r}")
