"""Optimal transport with a dustbin, and reading matches off the assignment."""

from __future__ import annotations

import math

import torch


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, iterations: int) -> torch.Tensor:
    """Balanced log-domain Sinkhorn on the (m+1, n+1) matrix with a dustbin row and column.

    scores: (B, m, n) similarity; dustbin: scalar score of the dustbin.
    Marginals: every real row and column 1, the dustbin row n and the dustbin column m,
    all divided by m + n. (The authors' code uses N+1 / M+1, which does not balance when
    m != n.) Returns log P with rows of real keypoints summing to 1.
    """
    b, m, n = scores.shape
    dtype = scores.dtype
    bins0 = dustbin.to(dtype).expand(b, m, 1)
    bins1 = dustbin.to(dtype).expand(b, 1, n)
    corner = dustbin.to(dtype).expand(b, 1, 1)
    couplings = torch.cat([torch.cat([scores, bins0], -1), torch.cat([bins1, corner], -1)], 1)

    return sinkhorn(couplings, iterations)


def sinkhorn(couplings: torch.Tensor, iterations: int) -> torch.Tensor:
    """Log-domain Sinkhorn on a (B, m+1, n+1) coupling matrix whose last row and column are the
    dustbins, with the balanced marginals of `log_optimal_transport`. -inf entries stay 0."""
    b, m, n = couplings.shape[0], couplings.shape[1] - 1, couplings.shape[2] - 1
    device, dtype = couplings.device, couplings.dtype
    norm = -math.log(m + n)
    log_mu = torch.full((m + 1,), norm, device=device, dtype=dtype)
    log_nu = torch.full((n + 1,), norm, device=device, dtype=dtype)
    log_mu[m] = math.log(n) + norm if n > 0 else -math.inf
    log_nu[n] = math.log(m) + norm if m > 0 else -math.inf
    log_mu, log_nu = log_mu.expand(b, -1), log_nu.expand(b, -1)

    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1)
    return couplings + u.unsqueeze(2) + v.unsqueeze(1) - norm


def mutual_matches(log_assignment: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual argmax on the inner (m, n) matrix, kept where the probability exceeds `threshold`.

    Returns matches0 (B, m) long: index into image 1 or -1, and their probabilities (B, m).
    """
    inner = log_assignment[:, :-1, :-1]
    b, m, n = inner.shape
    if m == 0 or n == 0:
        return inner.new_full((b, m), -1, dtype=torch.long), inner.new_zeros((b, m))
    best0 = inner.max(2)
    best1 = inner.max(1)
    arange0 = torch.arange(m, device=inner.device).unsqueeze(0)
    mutual = best1.indices.gather(1, best0.indices) == arange0
    prob = best0.values.exp()
    valid = mutual & (prob > threshold)
    matches0 = torch.where(valid, best0.indices, torch.full_like(best0.indices, -1))
    return matches0, torch.where(valid, prob, torch.zeros_like(prob))


def matchability(log_assignment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """1 - dustbin probability of every keypoint of image 0 and image 1: (B, m), (B, n)."""
    p = log_assignment.exp()
    m, n = p.shape[1] - 1, p.shape[2] - 1
    row = 1.0 - p[:, :m, n]
    col = 1.0 - p[:, m, :n]
    return row.clamp(0, 1), col.clamp(0, 1)
