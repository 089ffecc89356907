"""EIMP's adaptive pooling: which keypoints go on to the next block.

Pure functions on one pair (batch size 1). They return indices into the CURRENT keypoint
set; the caller composes them with its map to the original keypoints.
"""

from __future__ import annotations

import torch

from .imp import BlockAttention, received_attention  # noqa: F401 (received_attention re-exported)
from .sinkhorn import matchability


def _scores(attention: torch.Tensor) -> torch.Tensor:
    """Per-key scores from probabilities (B, H, Nq, Nk), or scores already reduced (Nk,)."""
    return received_attention(attention) if attention.dim() == 4 else attention


def prunable(num_keypoints: int, min_keypoints: int) -> bool:
    """Can pooling remove anything from a set of this size? Sets at the floor are kept whole."""
    return num_keypoints > min_keypoints


def _keep(candidates: torch.Tensor, self_score: torch.Tensor, cross_score: torch.Tensor, min_keypoints: int) -> torch.Tensor:
    n = candidates.numel()
    if not prunable(n, min_keypoints) or not bool(candidates.any()):
        return torch.arange(n, device=candidates.device)
    keep = candidates.clone()
    keep |= self_score >= self_score[candidates].median()
    keep |= cross_score >= cross_score[candidates].median()
    return torch.nonzero(keep).squeeze(1)


def best_match_probability(log_assignment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Probability of each keypoint's best partner in the other image: (B, m), (B, n)."""
    # exp is increasing: the maxima of the log matrix, exponentiated, without an exp of all of it.
    inner = log_assignment[:, :-1, :-1]
    return inner.amax(2).exp(), inner.amax(1).exp()


def adaptive_pooling(
    log_assignment: torch.Tensor,
    attention: BlockAttention,  # probabilities, or received_attention of them
    threshold: float,
    min_keypoints: int,  # MatcherOptions.min_pool_keypoints is the one default
    candidates: str = "best_match",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the keypoints to keep in image 0 and image 1.

    Candidates have a best-partner probability (the paper's "matched keypoints", the default) or a
    matchability (1 - dustbin probability; candidates="matchability") >= threshold, where the caller sets
    threshold = theta_m * r with r the inlier ratio of the current pose: an uncertain pose lowers
    the bar and keeps more. Kept as well: keypoints whose self or cross attention score is at
    least the median score of the candidates. Sets of min_keypoints or fewer, or without any
    candidate, are kept whole.
    """
    if candidates == "best_match":
        match0, match1 = best_match_probability(log_assignment)
    else:
        match0, match1 = matchability(log_assignment)
    self0, self1 = _scores(attention.self0), _scores(attention.self1)
    # Cross attention received by image-0 keypoints comes from image-1 queries, and vice versa.
    cross0, cross1 = _scores(attention.cross1), _scores(attention.cross0)
    keep0 = _keep(match0[0] >= threshold, self0, cross0, min_keypoints)
    keep1 = _keep(match1[0] >= threshold, self1, cross1, min_keypoints)
    return keep0, keep1
