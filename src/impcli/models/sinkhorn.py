"""Optimal transport with a dustbin, and reading matches off the assignment."""

from __future__ import annotations

import math

import torch

from .workspace import Workspace

#: The fast Sinkhorn gives its answer only if every row and column sum it divided by stayed above
#: this (relative to the largest kernel entry, 1). Kernel terms that underflow to zero are each
#: below float32's smallest normal number (1.2e-38); at 8k keypoints they can then change a sum
#: by at most 1e-34 / 1e-20 = 1e-14 of itself, far below float32's resolution.
SCALING_FLOOR = 1e-20

#: What the fast Sinkhorn's matrix-vector products accumulate in by default (`scaling_sinkhorn`).
ACCUMULATE = torch.float64


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, iterations: int,
                          fast: bool = True) -> torch.Tensor:
    """Balanced Sinkhorn on the (m+1, n+1) matrix with a dustbin row and column.

    scores: (B, m, n) similarity; dustbin: scalar score of the dustbin.
    Marginals: every real row and column 1, the dustbin row n and the dustbin column m,
    all divided by m + n. (The authors' code uses N+1 / M+1, which does not balance when
    m != n.) Returns log P with rows of real keypoints summing to 1.
    fast: `sinkhorn`'s choice of iteration (the scaling form at inference).
    """
    b, m, n = scores.shape
    dtype = scores.dtype
    bins0 = dustbin.to(dtype).expand(b, m, 1)
    bins1 = dustbin.to(dtype).expand(b, 1, n)
    corner = dustbin.to(dtype).expand(b, 1, 1)
    couplings = torch.cat([torch.cat([scores, bins0], -1), torch.cat([bins1, corner], -1)], 1)

    return sinkhorn(couplings, iterations, fast)


def _log_marginals(couplings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """log mu (B, m+1), log nu (B, n+1) and the log of the normalisation 1 / (m + n)."""
    b, m, n = couplings.shape[0], couplings.shape[1] - 1, couplings.shape[2] - 1
    device, dtype = couplings.device, couplings.dtype
    norm = -math.log(m + n)
    log_mu = torch.full((m + 1,), norm, device=device, dtype=dtype)
    log_nu = torch.full((n + 1,), norm, device=device, dtype=dtype)
    log_mu[m] = math.log(n) + norm if n > 0 else -math.inf
    log_nu[n] = math.log(m) + norm if m > 0 else -math.inf
    return log_mu.expand(b, -1), log_nu.expand(b, -1), norm


def sinkhorn(couplings: torch.Tensor, iterations: int, fast: bool = True, *, workspace: Workspace | None = None,
             overwrite: bool = False, accumulate: torch.dtype = ACCUMULATE) -> torch.Tensor:
    """Sinkhorn on a (B, m+1, n+1) coupling matrix whose last row and column are the dustbins,
    with the balanced marginals of `log_optimal_transport`. -inf entries stay 0.

    fast (and no gradient asked for): `scaling_sinkhorn`, the same iteration with matrix-vector
    products, which hands over to `log_sinkhorn` by itself where it cannot keep float32
    precision; `workspace` and `overwrite` (the result written over `couplings`, which the
    caller no longer needs) save it allocations, `accumulate` is its kernel's type. Otherwise
    (training, or fast=False):
    `log_sinkhorn`, the log-domain reference.
    """
    needs_grad = torch.is_grad_enabled() and couplings.requires_grad
    if fast and not needs_grad and iterations > 0 and min(couplings.shape[1:]) > 1:
        log_p = scaling_sinkhorn(couplings, iterations, workspace=workspace, overwrite=overwrite,
                                 accumulate=accumulate)
        if log_p is not None:
            return log_p
    return log_sinkhorn(couplings, iterations)


def log_sinkhorn(couplings: torch.Tensor, iterations: int) -> torch.Tensor:
    """The log-domain iteration (two logsumexp over the whole matrix per iteration): exact in
    float32 whatever the scores, differentiable; the reference the fast form is tested against."""
    log_mu, log_nu, norm = _log_marginals(couplings)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1)
    return couplings + u.unsqueeze(2) + v.unsqueeze(1) - norm


def scaling_sinkhorn(couplings: torch.Tensor, iterations: int, *, workspace: Workspace | None = None,
                     overwrite: bool = False, accumulate: torch.dtype = ACCUMULATE) -> torch.Tensor | None:
    """`log_sinkhorn`'s iterates computed with one exponential of the matrix and then two
    matrix-vector products per iteration (the scaling-vector form), or None where float32
    could not hold them.

    The kernel is K = exp(C - alpha_i - beta_j), with alpha the row maxima of C and beta the
    column maxima of C - alpha: every entry is at most 1, and every row and column holds a 1,
    so K neither overflows nor loses a whole row. The potentials u, v stay in the log domain;
    each product is taken with exp(w - max w), which is at most 1 as well:

        u_i = log mu_i - logsumexp_j (C_ij + v_j)
            = log mu_i - alpha_i - s - log sum_j K_ij exp(v_j + beta_j - s),  s = max_j (v_j + beta_j)

    and likewise for v. The iterates are those of `log_sinkhorn` up to float32 rounding, unless a
    sum falls below SCALING_FLOOR: then None (couplings untouched), and the caller runs the
    log-domain form. (Realistic scores never get there; scores spanning thousands of logits
    still run here, and closer to a float64 answer than `log_sinkhorn` in float32.)
    The kernel goes in the workspace's slot "sinkhorn" if one is given; overwrite: log P is
    written over `couplings`.
    """
    log_mu, log_nu, norm = _log_marginals(couplings)
    alpha = couplings.amax(2)  # (B, m+1): finite, the dustbin column is
    # The products accumulate in float64 by default: a float32 matrix-vector product sums its
    # 2k-8k terms in order and loses ~1e-6 of each sum, ~2e-5 over ten iterations, twice what
    # log_sinkhorn's float32 loses; in float64 the iterates stay within ~3e-6 of a float64
    # log_sinkhorn. accumulate=float32 halves the memory read per product (at 2k, 24 ms
    # against 49 ms) and stays within ~4e-5 in log probability; the matcher takes it
    # (pipeline.iterative.SINKHORN_KERNEL), as it changed no match on the development sets.
    shape = couplings.shape
    kernel = (torch.empty(shape, dtype=accumulate, device=couplings.device) if workspace is None
              else workspace.take("sinkhorn", shape, accumulate, couplings.device))
    torch.sub(couplings, alpha.unsqueeze(2), out=kernel)
    beta = kernel.amax(1)  # (B, n+1)
    kernel.sub_(beta.unsqueeze(1)).exp_()
    kernel_t = kernel.transpose(1, 2)
    log_mu, log_nu = log_mu.to(accumulate), log_nu.to(accumulate)
    alpha, beta = alpha.to(accumulate), beta.to(accumulate)
    v = torch.zeros_like(log_nu)
    u = torch.zeros_like(log_mu)
    smallest = kernel.new_ones(())
    for _ in range(iterations):
        w = v + beta
        s = w.amax(1, keepdim=True)
        sums = torch.bmm(kernel, (w - s).exp().unsqueeze(2)).squeeze(2)
        smallest = torch.minimum(smallest, sums.min())
        u = log_mu - alpha - s - sums.log()
        w = u + alpha
        s = w.amax(1, keepdim=True)
        sums = torch.bmm(kernel_t, (w - s).exp().unsqueeze(2)).squeeze(2)
        smallest = torch.minimum(smallest, sums.min())
        v = log_nu - beta - s - sums.log()
    del kernel, kernel_t
    if not bool(smallest >= SCALING_FLOOR):  # also False for NaN
        return None
    u, v = u.to(couplings.dtype).unsqueeze(2), (v - norm).to(couplings.dtype).unsqueeze(1)
    log_p = couplings.add_(u) if overwrite else couplings + u
    return log_p.add_(v)


def mutual_matches(log_assignment: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual argmax on the inner (m, n) matrix, kept where the probability exceeds `threshold`.

    Returns matches0 (B, m) long: index into image 1 or -1, and their probabilities (B, m).
    """
    inner = log_assignment[:, :-1, :-1]
    b, m, n = inner.shape
    if m == 0 or n == 0:
        return inner.new_full((b, m), -1, dtype=torch.long), inner.new_zeros((b, m))
    best0 = inner.max(2)
    best1 = column_argmax(inner)
    arange0 = torch.arange(m, device=inner.device).unsqueeze(0)
    mutual = best1.gather(1, best0.indices) == arange0
    prob = best0.values.exp()
    valid = mutual & (prob > threshold)
    matches0 = torch.where(valid, best0.indices, torch.full_like(best0.indices, -1))
    return matches0, torch.where(valid, prob, torch.zeros_like(prob))


def column_argmax(matrix: torch.Tensor) -> torch.Tensor:
    """matrix.max(1).indices (B, n) of a (B, m, n) matrix: the first row holding each column's
    maximum, or m for a column whose maximum is NaN.

    torch's reduction with indices across rows walks the matrix column by column (at 2k x 2k
    five times as long as the rest of mutual_matches); the maxima alone reduce row by row, and
    the rows that hold them are found with one comparison.
    """
    b, m, n = matrix.shape
    batch, rows, cols = torch.nonzero(matrix == matrix.amax(1, keepdim=True), as_tuple=True)
    first = torch.full((b * n,), m, dtype=torch.long, device=matrix.device)
    return first.scatter_reduce_(0, batch * n + cols, rows, reduce="amin").view(b, n)


def matchability(log_assignment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """1 - dustbin probability of every keypoint of image 0 and image 1: (B, m), (B, n)."""
    m, n = log_assignment.shape[1] - 1, log_assignment.shape[2] - 1
    # Only the dustbin column and row are read: exponentiate those, not the whole matrix.
    row = 1.0 - log_assignment[:, :m, n].exp()
    col = 1.0 - log_assignment[:, m, :n].exp()
    return row.clamp(0, 1), col.clamp(0, 1)
