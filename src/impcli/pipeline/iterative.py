"""The test-time loop of IMP / EIMP: block, match, estimate the pose, stop or prune, repeat.

Then pose-guided matching with the final F, and one last robust estimate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..features.base import Features
from ..geometry.epipolar import sampson_distance_matrix_torch
from ..geometry.pose import pose_change
from ..models.imp import IMP
from ..models.pooling import adaptive_pooling, received_attention
from ..models.sinkhorn import mutual_matches, sinkhorn
from .geometry import PoseEstimate, estimate_pose, ransac_threshold_px
from .options import MatcherOptions


@dataclass
class LoopOutcome:
    """What the loop hands back: matches in ORIGINAL keypoint indices, and the trace."""

    matches: np.ndarray  # (M, 2) int64
    scores: np.ndarray  # (M,) float32
    pose: PoseEstimate | None
    iterations: list[dict] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)


def _to_tensors(f: Features, device: torch.device):
    kpts = torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None].to(device)
    scores = torch.from_numpy(np.ascontiguousarray(f.scores, np.float32))[None].to(device)
    desc = torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(device)
    size = torch.tensor([f.image_size], dtype=torch.float32, device=device)
    return kpts, scores, desc, size


def _discard(_: torch.Tensor) -> None:
    return None


def _pairs(matches0: torch.Tensor, scores0: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(1, m) -> current-index pairs (M, 2) and their scores."""
    idx0 = torch.nonzero(matches0[0] >= 0).squeeze(1)
    pairs = torch.stack([idx0, matches0[0, idx0]], 1)
    return pairs.cpu().numpy().astype(np.int64), scores0[0, idx0].cpu().numpy().astype(np.float32)


def pose_guided_matches(
    log_assignment: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    F: np.ndarray,
    threshold_px: float,
    match_threshold: float,
    renormalize: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero the assignment where the Sampson distance under F exceeds threshold_px, match again.

    kpts (m, 2), (n, 2) in pixels. Only pairs within the epipolar band can come out.
    renormalize: Sinkhorn iterations on the gated matrix (0: the paper's plain mask).
    """
    F_t = torch.as_tensor(F, dtype=torch.float64, device=kpts0.device)
    dist_sq = sampson_distance_matrix_torch(F_t, kpts0.double(), kpts1.double())
    gated = log_assignment.clone()
    inner = gated[0, :-1, :-1]
    inner.masked_fill_(~(dist_sq <= threshold_px**2), float("-inf"))
    if renormalize:
        # Transport again inside the band: mass that sat on pairs the pose rules out moves to
        # the pairs it allows (or the dustbin), instead of vanishing.
        gated = sinkhorn(gated, renormalize)
    return mutual_matches(gated, match_threshold)


@torch.no_grad()
def run_loop(
    model: IMP,
    feats0: Features,
    feats1: Features,
    opts: MatcherOptions,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
) -> LoopOutcome:
    device = next(model.parameters()).device
    cfg = model.config
    theta_m = cfg.match_threshold if opts.match_threshold is None else opts.match_threshold
    num_blocks = min(opts.num_blocks or cfg.num_blocks, cfg.num_blocks)
    size0, size1 = feats0.image_size, feats1.image_size
    ransac_px = ransac_threshold_px(size0, size1, opts.ransac_threshold)
    pooling = opts.use_pooling

    k0, s0, d0, z0 = _to_tensors(feats0, device)
    k1, s1, d1, z1 = _to_tensors(feats1, device)
    x0, x1 = model.encode(k0, s0, d0, z0), model.encode(k1, s1, d1, z1)
    # Maps from the current (possibly pruned) keypoint sets to the original indices.
    keep0 = torch.arange(len(feats0), device=device)
    keep1 = torch.arange(len(feats1), device=device)
    kp0_all, kp1_all = feats0.keypoints, feats1.keypoints

    trace: list[dict] = []
    flags: list[str] = []
    pose: PoseEstimate | None = None
    previous: PoseEstimate | None = None
    log_p = None
    pairs = np.zeros((0, 2), np.int64)
    scores = np.zeros((0,), np.float32)
    for t in range(num_blocks):
        start = time.perf_counter()
        entry = {"block": t + 1, "keypoints0": int(len(keep0)), "keypoints1": int(len(keep1))}
        # Keep only what pooling reads: per-key scores (EIMP) or nothing (IMP); the full
        # attention matrices are 4 x N^2 floats each, 1 GB apiece at 8k keypoints.
        x0, x1, attention = model.block(t, x0, x1, received_attention if pooling else _discard)
        is_last = t == num_blocks - 1
        if not (pooling or is_last or t + 1 >= opts.first_pose_block):
            # Nothing reads this block's matches: IMP skips its Sinkhorn (half a block's time).
            entry["time_s"] = time.perf_counter() - start
            trace.append(entry)
            continue
        log_p = model.assign(t, x0, x1)
        matches0, mscores = mutual_matches(log_p, theta_m)
        pairs, scores = _pairs(matches0, mscores)
        entry["matches"] = int(len(pairs))

        wants_pose = (t + 1 >= opts.first_pose_block) or (pooling and not is_last)
        estimate = None
        if wants_pose:
            idx0, idx1 = keep0.cpu().numpy()[pairs[:, 0]], keep1.cpu().numpy()[pairs[:, 1]]
            estimate = estimate_pose(
                kp0_all[idx0], kp1_all[idx1], size0, size1, K0, K1, ransac_px, opts.ransac_confidence
            )
            entry["inliers"] = int(estimate.geometry.num_inliers) if estimate.ok else 0
            if estimate.ok:
                pose = estimate
        converged = False
        if t + 1 >= opts.first_pose_block and estimate is not None:
            if previous is not None and estimate.R is not None and previous.R is not None:
                d_rot, d_trans = pose_change(previous.R, previous.t, estimate.R, estimate.t)
                entry["pose_change_deg"] = float(max(d_rot, d_trans))
                converged = opts.early_stop and max(d_rot, d_trans) < opts.pose_threshold_deg
            previous = estimate if estimate.R is not None else None

        if pooling and not converged and not is_last:
            ratio = 1.0
            if opts.pose_uncertainty:
                ratio = estimate.geometry.inlier_ratio if estimate is not None and estimate.ok else 0.0
            sel0, sel1 = adaptive_pooling(log_p, attention, theta_m * ratio, opts.min_pool_keypoints,
                                          opts.pool_candidates)
            if len(sel0) < len(keep0):
                x0, keep0 = x0.index_select(1, sel0), keep0[sel0]
            if len(sel1) < len(keep1):
                x1, keep1 = x1.index_select(1, sel1), keep1[sel1]
        entry["time_s"] = time.perf_counter() - start
        trace.append(entry)
        if converged:
            break

    if log_p is None:
        return LoopOutcome(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), None, trace, ["no_keypoints"])
    if pose is None:
        flags.append("no_pose")
    if pose is not None and pose.from_prior:
        flags.append("early_stop_used_pinhole_prior")

    # Pose-guided matching on the keypoints still in play, with the last good F.
    if opts.pose_guided and pose is not None and pose.geometry.F is not None:
        start = time.perf_counter()
        cur0 = torch.from_numpy(kp0_all).to(device)[keep0]
        cur1 = torch.from_numpy(kp1_all).to(device)[keep1]
        gate = opts.guided_threshold * max(max(size0), max(size1))
        matches0, mscores = pose_guided_matches(log_p, cur0, cur1, pose.geometry.F, gate, theta_m,
                                                opts.guided_renormalize)
        pairs, scores = _pairs(matches0, mscores)
        trace.append({"stage": "pose_guided", "matches": int(len(pairs)), "time_s": time.perf_counter() - start})

    matches = np.stack([keep0.cpu().numpy()[pairs[:, 0]], keep1.cpu().numpy()[pairs[:, 1]]], 1).astype(np.int64)
    return LoopOutcome(matches.reshape(-1, 2), scores, pose, trace, flags)
