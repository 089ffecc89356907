"""Training losses: the per-block assignment NLL and the paper's pose-consistency terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry.epipolar import sampson_distance_torch, weighted_eight_point
from ..models.sinkhorn import mutual_matches


@dataclass
class LossWeights:
    """alpha_m, alpha_p, alpha_g of the paper (0.6 / 0.2 / 0.2); pose=False drops the pose terms."""

    assignment: float = 0.6
    pose: float = 0.2
    epipolar: float = 0.2
    use_pose: bool = True
    # Sampson errors are clipped (in px) so one wild F cannot dominate a batch.
    max_epipolar_px: float = 10.0


def assignment_nll(
    log_p: torch.Tensor, gt_matches: torch.Tensor, unmatched0: torch.Tensor, unmatched1: torch.Tensor
) -> torch.Tensor:
    """Negative log-likelihood of GT matches and of unmatched keypoints going to the dustbin.

    log_p (m+1, n+1) for one pair; gt_matches (K, 2) long; unmatched0 (m,), unmatched1 (n,) bool.
    Each term is normalised by its own count (as SGMNet), so pairs with few matches still teach.
    """
    m, n = log_p.shape[0] - 1, log_p.shape[1] - 1
    terms = []
    if len(gt_matches):
        terms.append(-log_p[gt_matches[:, 0], gt_matches[:, 1]].mean())
    neg = torch.cat([log_p[:m, n][unmatched0], log_p[m, :n][unmatched1]])
    if len(neg):
        terms.append(-neg.mean())
    if not terms:
        return log_p.sum() * 0.0
    return torch.stack(terms).sum() / len(terms)


def _align_sign(f: torch.Tensor, f_gt: torch.Tensor) -> torch.Tensor:
    sign = torch.sign((f * f_gt).sum())
    return f * torch.where(sign == 0, torch.ones_like(sign), sign)


def pose_consistency(
    log_p: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    gt_matches: torch.Tensor,
    F_gt: torch.Tensor,
    threshold: float,
    max_px: float,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """L_p and L_pg + L_mg for one block of one pair, or None with fewer than 8 predicted matches.

    The block's matches (mutual argmax over threshold) weighted by their probabilities give F
    through a differentiable weighted 8-point; F is compared with F_gt (unit norm, sign-aligned),
    GT matches are scored under F, and predicted matches under F_gt (weighted by their scores,
    so confident wrong matches are pushed down).
    """
    matches0, _ = mutual_matches(log_p[None], threshold)
    idx0 = torch.nonzero(matches0[0] >= 0).squeeze(1)
    if len(idx0) < 8:
        return None
    idx1 = matches0[0, idx0]
    weights = log_p[idx0, idx1].exp()
    x0, x1 = kpts0[idx0], kpts1[idx1]
    f = weighted_eight_point(x0, x1, weights)
    if f is None or not torch.isfinite(f).all():
        return None
    f_gt = F_gt / F_gt.norm()
    loss_pose = (_align_sign(f, f_gt) - f_gt).norm()

    def clipped(err_sq: torch.Tensor) -> torch.Tensor:
        return err_sq.clamp_min(1e-12).sqrt().clamp(max=max_px) / max_px

    loss_gt_under_f = (
        clipped(sampson_distance_torch(f, kpts0[gt_matches[:, 0]], kpts1[gt_matches[:, 1]])).mean()
        if len(gt_matches)
        else loss_pose * 0.0
    )
    err_pred = clipped(sampson_distance_torch(F_gt, x0, x1))
    loss_pred_under_gt = (weights * err_pred).sum() / weights.sum().clamp_min(1e-6)
    return loss_pose, loss_gt_under_f + loss_pred_under_gt


def total_loss(
    outputs: list[torch.Tensor], batch: dict[str, torch.Tensor], weights: LossWeights, threshold: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """Average over blocks and pairs of alpha_m L_m + alpha_p L_p + alpha_g (L_pg + L_mg)."""
    num_pairs = outputs[0].shape[0]
    losses, log = [], {"assignment": 0.0, "pose": 0.0, "epipolar": 0.0, "pose_terms": 0}
    for t, log_p in enumerate(outputs):
        for b in range(num_pairs):
            gt = batch["gt_matches"][b]
            l_m = assignment_nll(log_p[b], gt, batch["unmatched0"][b], batch["unmatched1"][b])
            loss = weights.assignment * l_m
            log["assignment"] += l_m.item()
            if weights.use_pose:
                terms = pose_consistency(
                    log_p[b],
                    batch["keypoints0"][b],
                    batch["keypoints1"][b],
                    gt,
                    batch["F"][b],
                    threshold,
                    weights.max_epipolar_px,
                )
                if terms is not None:
                    l_p, l_g = terms
                    loss = loss + weights.pose * l_p + weights.epipolar * l_g
                    log["pose"] += l_p.item()
                    log["epipolar"] += l_g.item()
                    log["pose_terms"] += 1
            losses.append(loss)
    count = len(outputs) * num_pairs
    log["assignment"] /= count
    if log["pose_terms"]:
        log["pose"] /= log["pose_terms"]
        log["epipolar"] /= log["pose_terms"]
    return torch.stack(losses).mean(), log
