"""Epipolar geometry: essential and fundamental matrices, epipolar errors, the 8-point solver.

Conventions used throughout the project:

* A match is a pair (x0, x1), x0 a pixel in image 0 and x1 a pixel in image 1.
* The epipolar constraint is ``x1^T F x0 = 0`` (homogeneous pixels) and ``x1^T E x0 = 0``
  (homogeneous normalised coordinates), so ``F x0`` is the epipolar line of x0 in image 1.
* The relative pose (R, t) maps image-0 camera coordinates to image-1 camera coordinates,
  ``X1 = R X0 + t``, hence ``E = [t]x R`` and ``F = K1^-T E K0^-1``.
* Sampson "distances" are SQUARED (pixels^2), as in most of the matching literature; take
  the square root for a distance in pixels.

The numpy functions accept unbatched arrays; the torch functions broadcast over leading
batch dimensions, ``(..., N, 2)`` points and ``(..., 3, 3)`` matrices.
"""

from __future__ import annotations

import contextlib
from typing import ContextManager

import numpy as np
import torch

# Floor for the Sampson denominator. It is zero only at an epipole, where the first-order
# approximation is undefined; sqrt(tiny) keeps value and gradient finite (the numerator is
# bounded far below 1/sqrt(tiny) for any real image) while leaving every other case exact.
_NP_FLOOR = float(np.sqrt(np.finfo(np.float64).tiny))


def _torch_floor(dtype: torch.dtype) -> float:
    return float(torch.finfo(dtype).tiny) ** 0.5


def _full_precision(*tensors: torch.Tensor) -> tuple[ContextManager, list[torch.Tensor]]:
    """Tensors in at least float32, and a context with autocast off.

    Epipolar residuals of pixel coordinates cancel catastrophically in half precision, and
    eigh has no half kernels, so these functions opt out of (bf16) autocast during training.
    """
    dtype = torch.float32
    for t in tensors:
        dtype = torch.promote_types(dtype, t.dtype)
    try:
        context: ContextManager = torch.autocast(device_type=tensors[0].device.type, enabled=False)
    except RuntimeError:  # a device type without autocast: nothing to switch off
        context = contextlib.nullcontext()
    return context, [t.to(dtype) for t in tensors]


# --------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix [v]x, so that ``skew(v) @ w == np.cross(v, w)``."""
    v = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def to_homogeneous(x: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 3) by appending ones."""
    x = np.asarray(x, dtype=np.float64)
    return np.concatenate([x, np.ones_like(x[..., :1])], axis=-1)


def pixels_to_normalized(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) to normalised camera coordinates ``K^-1 [x, 1]`` (N, 2)."""
    xh = to_homogeneous(x) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    return xh[..., :2] / xh[..., 2:]


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t]x R for the pose X1 = R X0 + t (not rescaled: |t| sets its scale)."""
    return skew(t) @ np.asarray(R, dtype=np.float64)


def fundamental_from_essential(E: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F = K1^-T E K0^-1, the pixel-space form of E (not rescaled)."""
    K0_inv = np.linalg.inv(np.asarray(K0, dtype=np.float64))
    K1_inv = np.linalg.inv(np.asarray(K1, dtype=np.float64))
    return K1_inv.T @ np.asarray(E, dtype=np.float64) @ K0_inv


def normalize_F(F: np.ndarray) -> np.ndarray:
    """Unit Frobenius norm, sign chosen so that the largest-magnitude entry is positive.

    F is only defined up to a non-zero scale; this picks one representative so that two
    estimates can be compared entry by entry. Raises ValueError for a zero or non-finite F.
    """
    F = np.asarray(F, dtype=np.float64)
    norm = np.linalg.norm(F)
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError("cannot normalise a zero or non-finite matrix")
    F = F / norm
    return F if F.flat[np.argmax(np.abs(F))] > 0 else -F


def normalize_F_torch(F: torch.Tensor) -> torch.Tensor:
    """Batched, differentiable ``normalize_F`` for (..., 3, 3).

    The sign is piecewise constant, so gradients are those of ``F / |F|`` (ties between
    two largest entries of opposite sign are a measure-zero set). A zero F stays zero.
    """
    flat = F.flatten(-2)
    norm = flat.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(F.dtype).tiny)
    flat = flat / norm
    largest = flat.gather(-1, flat.abs().argmax(dim=-1, keepdim=True))
    sign = torch.where(largest < 0, -1.0, 1.0).to(flat.dtype)
    return (flat * sign).unflatten(-1, (3, 3))


# --------------------------------------------------------------------------------------
# Epipolar errors
# --------------------------------------------------------------------------------------


def sampson_distance(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """SQUARED Sampson error (pixels^2) of each pair (x0[i], x1[i]) under x1^T F x0 = 0.

    ``(x1^T F x0)^2 / ((F x0)_1^2 + (F x0)_2^2 + (F^T x1)_1^2 + (F^T x1)_2^2)``, the
    first-order approximation of the squared reprojection error; independent of the scale
    of F. x0, x1: (N, 2); returns (N,).
    """
    F = np.asarray(F, dtype=np.float64)
    x0h, x1h = to_homogeneous(x0), to_homogeneous(x1)
    Fx0 = x0h @ F.T  # epipolar lines in image 1
    Ftx1 = x1h @ F  # epipolar lines in image 0
    residual = np.sum(x1h * Fx0, axis=-1)
    denom = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return residual**2 / np.maximum(denom, _NP_FLOOR)


def sampson_distance_matrix(
    F: np.ndarray, x0: np.ndarray, x1: np.ndarray, *, chunk_elements: int = 1 << 22
) -> np.ndarray:
    """SQUARED Sampson error (pixels^2) of EVERY pair (x0[i], x1[j]): (N0, N1) float64.

    For pose-guided matching. Memory stays at the output plus one block of
    ``chunk_elements`` temporaries (4k x 4k: 128 MB output, 32 MB scratch).
    """
    F = np.asarray(F, dtype=np.float64)
    x0h, x1h = to_homogeneous(x0), to_homogeneous(x1)
    Fx0 = x0h @ F.T  # (N0, 3)
    Ftx1 = x1h @ F  # (N1, 3)
    a = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2  # (N0,)
    b = Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2  # (N1,)
    out = Fx0 @ x1h.T  # residuals x1_j^T F x0_i, then squared and divided in place
    np.square(out, out=out)
    rows = max(1, chunk_elements // max(1, len(x1h)))
    for s in range(0, len(x0h), rows):
        denom = a[s : s + rows, None] + b[None, :]
        np.maximum(denom, _NP_FLOOR, out=denom)
        out[s : s + rows] /= denom
    return out


def sampson_distance_torch(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Differentiable, batched ``sampson_distance``: F (..., 3, 3), x0, x1 (..., N, 2) -> (..., N).

    SQUARED, pixels^2 (or the units of x). Same formula and epipole floor as the numpy version.
    Computed in at least float32 with autocast off.
    """
    context, (F, x0, x1) = _full_precision(F, x0, x1)
    with context:
        return _sampson(F, x0, x1)


def _sampson(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    x0h = torch.cat([x0, torch.ones_like(x0[..., :1])], dim=-1)
    x1h = torch.cat([x1, torch.ones_like(x1[..., :1])], dim=-1)
    Fx0 = x0h @ F.transpose(-1, -2)
    Ftx1 = x1h @ F
    residual = (x1h * Fx0).sum(-1)
    denom = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    return residual**2 / denom.clamp_min(_torch_floor(denom.dtype))


def sampson_distance_matrix_torch(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Batched ``sampson_distance_matrix``: F (..., 3, 3), x0 (..., N0, 2), x1 (..., N1, 2) -> (..., N0, N1).

    SQUARED. Vectorised with broadcasting; about three (N0, N1) temporaries at peak.
    Computed in at least float32 with autocast off.
    """
    context, (F, x0, x1) = _full_precision(F, x0, x1)
    with context:
        return _sampson_matrix(F, x0, x1)


def _sampson_matrix(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    x0h = torch.cat([x0, torch.ones_like(x0[..., :1])], dim=-1)
    x1h = torch.cat([x1, torch.ones_like(x1[..., :1])], dim=-1)
    Fx0 = x0h @ F.transpose(-1, -2)  # (..., N0, 3)
    Ftx1 = x1h @ F  # (..., N1, 3)
    residual = Fx0 @ x1h.transpose(-1, -2)  # (..., N0, N1)
    a = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2
    b = Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    denom = (a[..., :, None] + b[..., None, :]).clamp_min(_torch_floor(residual.dtype))
    return residual.square() / denom


def sampson_band_torch(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, threshold: float) -> torch.Tensor:
    """(N0, N1) bool: the pairs whose Sampson distance under F (3, 3) is at most `threshold`
    (pixels, not squared); x0 (N0, 2), x1 (N1, 2) in pixels.

    The same test as ``sampson_distance_matrix_torch(F, x0, x1) <= threshold**2``, made in
    float32 on conditioned coordinates (centred, one common scale s, F carried along and
    normalised) and in place: three passes over one (N0, N1) buffer instead of five float64
    temporaries (at 2k x 2k, ~8 ms against 48 ms). Sampson distances scale by s^2 under the
    common scaling, so the threshold does too; the residual is O(1) there, where float32's
    rounding moves a distance by ~1e-6 of itself.
    """
    with torch.autocast(device_type=x0.device.type, enabled=False):
        return _sampson_band(F.to(torch.float64), x0.to(torch.float64), x1.to(torch.float64), threshold)


def _sampson_band(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, threshold: float) -> torch.Tensor:
    c0, c1 = x0.mean(0), x1.mean(0)
    spread = torch.cat([(x0 - c0).abs().flatten(), (x1 - c1).abs().flatten(), x0.new_ones(1)]).max()
    s = 1.0 / spread
    T0 = torch.eye(3, dtype=torch.float64, device=x0.device)
    T1 = T0.clone()
    T0[:2, 2], T1[:2, 2] = c0, c1
    T0[:2, :2] *= spread
    T1[:2, :2] *= spread
    Fn = T1.T @ F @ T0  # F in conditioned coordinates: x1n^T Fn x0n = x1^T F x0
    Fn = (Fn / Fn.norm().clamp_min(1e-300)).float()
    x0h = torch.cat([((x0 - c0) * s).float(), x0.new_ones(len(x0), 1).float()], 1)
    x1h = torch.cat([((x1 - c1) * s).float(), x1.new_ones(len(x1), 1).float()], 1)
    Fx0, Ftx1 = x0h @ Fn.T, x1h @ Fn
    t = float(threshold * s) ** 2
    a = (Fx0[:, 0].square() + Fx0[:, 1].square()) * t
    b = (Ftx1[:, 0].square() + Ftx1[:, 1].square()) * t
    floor = _torch_floor(torch.float32) * t
    band = torch.matmul(Fx0, x1h.T).square_()  # residual^2
    band.sub_(b[None, :])
    # residual^2 / max(a + b, floor) <= t, with a and b already multiplied by t
    return band <= torch.maximum(a[:, None], floor - b[None, :])


def symmetric_epipolar_distance(
    x0: np.ndarray,
    x1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_0to1: np.ndarray | None = None,
    *,
    E: np.ndarray | None = None,
) -> np.ndarray:
    """SuperGlue's epipolar error of each match, in NORMALISED camera coordinates: (N,).

    ``r^2 * (1 / |(E p0)_12|^2 + 1 / |(E^T p1)_12|^2)`` with ``r = p1^T E p0``, i.e. the SUM
    OF SQUARED point-to-epipolar-line distances in both images (scale-free in E). A match
    is correct when this is below 5e-4 (SuperGlue's matching precision). Give the ground
    truth as T_0to1 (4x4 or 3x4, E = [t]x R) or directly as E.
    """
    if (T_0to1 is None) == (E is None):
        raise ValueError("give exactly one of T_0to1 and E")
    if E is None:
        T = np.asarray(T_0to1, dtype=np.float64)
        E = essential_from_pose(T[:3, :3], T[:3, 3])
    E = np.asarray(E, dtype=np.float64)
    p0 = to_homogeneous(pixels_to_normalized(x0, K0))
    p1 = to_homogeneous(pixels_to_normalized(x1, K1))
    Ep0 = p0 @ E.T
    Etp1 = p1 @ E
    residual = np.sum(p1 * Ep0, axis=-1)
    d0 = np.maximum(Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2, _NP_FLOOR)
    d1 = np.maximum(Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2, _NP_FLOOR)
    return residual**2 * (1.0 / d1 + 1.0 / d0)


# --------------------------------------------------------------------------------------
# Differentiable weighted 8-point algorithm
# --------------------------------------------------------------------------------------


class _SmallestEigenvector(torch.autograd.Function):
    """Eigenvector of the smallest eigenvalue of a symmetric matrix, with a safe backward.

    torch.linalg.eigh's backward divides by EVERY eigenvalue gap, so two equal eigenvalues
    anywhere in the spectrum give 0/0 = NaN even when only the smallest eigenvector is used
    (e.g. the two equal singular values of an essential-like F). The derivative of v0 only
    involves the gaps to lambda0:  dv0 = sum_{i>0} v_i (v_i^T dA v0) / (lambda0 - lambda_i).
    Those gaps are floored, so a repeated smallest eigenvalue (degenerate weights, fewer
    than eight effective points) gives a large but finite gradient instead of NaN.
    """

    @staticmethod
    def forward(ctx, A: torch.Tensor) -> torch.Tensor:
        eigenvalues, eigenvectors = torch.linalg.eigh(A)
        ctx.save_for_backward(eigenvalues, eigenvectors)
        return eigenvectors[..., :, 0]

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor) -> torch.Tensor:
        eigenvalues, V = ctx.saved_tensors
        gap = eigenvalues[..., :1] - eigenvalues  # lambda0 - lambda_i <= 0
        resolution = 100.0 * torch.finfo(V.dtype).eps
        floor = resolution * eigenvalues.abs().amax(dim=-1, keepdim=True)
        floor = torch.where(floor > 0, floor, resolution)  # the zero matrix: any unit scale
        gap = -gap.abs().clamp_min(floor)
        coeff = (V.transpose(-1, -2) @ grad_v.unsqueeze(-1)).squeeze(-1) / gap
        coeff[..., 0] = 0.0  # the unit-norm constraint: no change along v0 itself
        v0 = V[..., :, 0]
        B = (V @ coeff.unsqueeze(-1)) * v0.unsqueeze(-2)  # sum_i c_i v_i v0^T
        return 0.5 * (B + B.transpose(-1, -2))


def _smallest_eigenvector(A: torch.Tensor) -> torch.Tensor:
    return _SmallestEigenvector.apply(A)


def _hartley_transform(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Similarity (..., 3, 3) moving the weighted centroid to 0 and the weighted mean
    distance to sqrt(2); ``w`` is normalised to sum 1 over the last dim."""
    centroid = (w.unsqueeze(-1) * x).sum(-2)  # (..., 2)
    mean_dist = (w * (x - centroid.unsqueeze(-2)).norm(dim=-1)).sum(-1)
    scale = (2.0**0.5) / mean_dist.clamp_min(torch.finfo(x.dtype).eps)
    zero, one = torch.zeros_like(scale), torch.ones_like(scale)
    rows = [
        torch.stack([scale, zero, -scale * centroid[..., 0]], dim=-1),
        torch.stack([zero, scale, -scale * centroid[..., 1]], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def weighted_eight_point(
    x0: torch.Tensor,
    x1: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    eps: float = 1e-8,
) -> torch.Tensor:
    """Differentiable weighted, Hartley-normalised 8-point fundamental matrix.

    x0, x1: (..., N, 2) pixels (x1^T F x0 = 0); weights: (..., N), non-negative (None:
    uniform). Minimises ``sum_i w_i (x1_i^T F x0_i)^2`` over unit F in Hartley-normalised
    coordinates (weighted centroid and mean distance), projects to rank 2, un-normalises.
    Returns (..., 3, 3), unit Frobenius norm, largest-magnitude entry positive
    (``normalize_F_torch``), so the result has no sign ambiguity.

    Degenerate weights: every weight gets ``eps`` added (and all-zero weights, possible
    with eps = 0, count as uniform), so they fall back to the unweighted solution; a
    repeated smallest eigenvalue (fewer than eight points with weight) yields SOME finite F
    with finite (possibly large) gradients. Such an F is meaningless; callers should skip
    it, e.g. when fewer than eight weights are substantial.

    Computed in at least float32 with autocast off (the result has that dtype).
    """
    if weights is None:
        weights = torch.ones_like(x0[..., 0])
    context, (x0, x1, weights) = _full_precision(x0, x1, weights)
    with context:
        return _weighted_eight_point(x0, x1, weights, eps)


def _weighted_eight_point(x0: torch.Tensor, x1: torch.Tensor, weights: torch.Tensor, eps: float) -> torch.Tensor:
    w = weights.clamp_min(0.0) + eps
    total = w.sum(-1, keepdim=True)
    # All-zero weights (possible only with eps = 0): uniform. The inner where keeps the
    # unused branch, and so the gradient, free of 0/0.
    w = torch.where(total > 0, w / torch.where(total > 0, total, 1.0), 1.0 / w.shape[-1])

    T0 = _hartley_transform(x0, w)
    T1 = _hartley_transform(x1, w)
    x0n = x0 @ T0[..., :2, :2].transpose(-1, -2) + T0[..., None, :2, 2]
    x1n = x1 @ T1[..., :2, :2].transpose(-1, -2) + T1[..., None, :2, 2]

    # Row i of A is kron(x1_i, x0_i), so that A @ vec(F) (row-major) = x1^T F x0.
    x0h = torch.cat([x0n, torch.ones_like(x0n[..., :1])], dim=-1)
    x1h = torch.cat([x1n, torch.ones_like(x1n[..., :1])], dim=-1)
    A = (x1h.unsqueeze(-1) * x0h.unsqueeze(-2)).flatten(-2)  # (..., N, 9)
    M = A.transpose(-1, -2) @ (w.unsqueeze(-1) * A)  # (..., 9, 9) = A^T W A
    Fn = _smallest_eigenvector(M).unflatten(-1, (3, 3))

    # Closest rank-2 matrix: remove the smallest singular direction, F (I - v3 v3^T), with
    # v3 the smallest eigenvector of F^T F; this avoids differentiating a full SVD.
    v3 = _smallest_eigenvector(Fn.transpose(-1, -2) @ Fn)
    eye = torch.eye(3, dtype=Fn.dtype, device=Fn.device)
    Fn = Fn @ (eye - v3.unsqueeze(-1) * v3.unsqueeze(-2))

    F = T1.transpose(-1, -2) @ Fn @ T0
    return normalize_F_torch(F)
