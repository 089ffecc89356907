"""The test-time loop of IMP / EIMP: block, match, estimate the pose, stop or prune, repeat.

Then pose-guided matching with the final F, and one last robust estimate.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np
import torch

from ..devices import resolve_precision
from ..features.base import Features
from ..geometry.epipolar import sampson_band_torch
from ..geometry.pose import pose_change
from ..models.imp import IMP, KeyScores
from ..models.pooling import adaptive_pooling, prunable
from ..models.sinkhorn import mutual_matches, sinkhorn
from ..models.workspace import Workspace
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


def _pairs(matches0: torch.Tensor, scores0: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(1, m) -> current-index pairs (M, 2) and their scores."""
    idx0 = torch.nonzero(matches0[0] >= 0).squeeze(1)
    pairs = torch.stack([idx0, matches0[0, idx0]], 1)
    return pairs.cpu().numpy().astype(np.int64), scores0[0, idx0].cpu().numpy().astype(np.float32)


#: The type of the fast Sinkhorn's kernel and sums in matching (`models.sinkhorn.scaling_sinkhorn`).
#: float32 reads half the memory of float64 per matrix-vector product; on the five development
#: sets every one of 204 results (pairs x IMP / EIMP, RootSIFT) came out as with float64 sums:
#: the same matches, correct matches, blocks and pose error (README, Speed), and so did the 204
#: with ALIKED.
SINKHORN_KERNEL = torch.float32


def pose_guided_matches(
    log_assignment: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    F: np.ndarray,
    threshold_px: float,
    match_threshold: float,
    renormalize: int = 0,
    fast: bool = True,
    workspace: Workspace | None = None,
    accumulate: torch.dtype = SINKHORN_KERNEL,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero the assignment where the Sampson distance under F exceeds threshold_px, match again.

    kpts (m, 2), (n, 2) in pixels. Only pairs within the epipolar band can come out.
    renormalize: Sinkhorn iterations on the gated matrix (0: the paper's plain mask); fast and
    workspace, accumulate: which Sinkhorn, its memory and kernel type (`models.sinkhorn.sinkhorn`).
    """
    band = sampson_band_torch(torch.as_tensor(F, device=kpts0.device), kpts0, kpts1, threshold_px)
    gated = log_assignment.clone()
    gated[0, :-1, :-1].masked_fill_(~band, float("-inf"))
    if renormalize:
        # Transport again inside the band: mass that sat on pairs the pose rules out moves to
        # the pairs it allows (or the dustbin), instead of vanishing.
        gated = sinkhorn(gated, renormalize, fast, workspace=workspace, overwrite=True, accumulate=accumulate)
    return mutual_matches(gated, match_threshold)


def _pose_has_converged(previous: PoseEstimate | None, estimate: PoseEstimate, opts: MatcherOptions,
                        entry: dict) -> bool:
    """The paper's stop test: R and t moved less than theta_P since the previous block."""
    if previous is None or estimate.R is None or previous.R is None:
        return False
    d_rot, d_trans = pose_change(previous.R, previous.t, estimate.R, estimate.t)
    entry["pose_change_deg"] = float(max(d_rot, d_trans))
    supported = estimate.geometry.num_inliers >= opts.min_stop_inliers
    return opts.early_stop and supported and max(d_rot, d_trans) < opts.pose_threshold_deg


def _guides_better(estimate: PoseEstimate, guide: PoseEstimate | None, guide_with: str) -> bool:
    """Should `estimate` replace `guide` as the F that gates pose-guided matching?"""
    if not estimate.ok:
        return False
    if guide_with == "last" or guide is None:
        return True
    return estimate.geometry.num_inliers >= guide.geometry.num_inliers  # ties go to the later block


def _blocks_in(precision: torch.dtype, device: torch.device):
    """The context the network blocks run in: autocast to `precision`, or nothing for float32."""
    return nullcontext() if precision == torch.float32 else torch.autocast(device.type, dtype=precision)


def _pool(x: torch.Tensor, keep: torch.Tensor, selected: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop the keypoints pooling did not select, and keep the map to original indices."""
    if len(selected) < len(keep):
        return x.index_select(1, selected), keep[selected]
    return x, keep


@dataclass
class _Images:
    """The two keypoint sets as the loop sees them: original pixels and sizes."""

    feats0: Features
    feats1: Features
    K0: np.ndarray | None
    K1: np.ndarray | None

    def estimate(self, pairs: np.ndarray, keep0: torch.Tensor, keep1: torch.Tensor, ransac_px: float,
                 confidence: float) -> PoseEstimate:
        """Robust pose of current-index pairs, in original pixels."""
        idx0, idx1 = keep0.cpu().numpy()[pairs[:, 0]], keep1.cpu().numpy()[pairs[:, 1]]
        return estimate_pose(self.feats0.keypoints[idx0], self.feats1.keypoints[idx1], self.feats0.image_size,
                             self.feats1.image_size, self.K0, self.K1, ransac_px, confidence, fall_back_to_F=False)


@torch.no_grad()
def run_loop(
    model: IMP,
    feats0: Features,
    feats1: Features,
    opts: MatcherOptions,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    precision: torch.dtype | None = None,
) -> LoopOutcome:
    """Blocks until the pose converges (or the last block), then pose-guided matching.

    precision: what the blocks run in (default: opts.precision resolved for the device). Under
    bf16 only the blocks autocast; the assignment scores, Sinkhorn, pooling's scores and the
    poses stay float32. Sinkhorn's kernel is SINKHORN_KERNEL under either.
    """
    device = next(model.parameters()).device
    cfg = model.config
    fast = opts.kernels != "reference"
    precision = precision or resolve_precision(opts.precision, device)
    accumulate = SINKHORN_KERNEL
    theta_m = opts.theta_m(cfg.match_threshold)
    num_blocks = min(opts.num_blocks or cfg.num_blocks, cfg.num_blocks)
    images = _Images(feats0, feats1, K0, K1)
    ransac_px = ransac_threshold_px(feats0.image_size, feats1.image_size, opts.ransac_threshold)
    pooling = opts.use_pooling
    floor = opts.min_pool_keypoints  # pooling keeps sets of this size or fewer whole

    k0, s0, d0, z0 = _to_tensors(feats0, device)
    k1, s1, d1, z1 = _to_tensors(feats1, device)
    x0, x1 = model.encode(k0, s0, d0, z0), model.encode(k1, s1, d1, z1)
    # Maps from the current (possibly pruned) keypoint sets to the original indices.
    keep0 = torch.arange(len(feats0), device=device)
    keep1 = torch.arange(len(feats1), device=device)

    workspace = Workspace()  # this call's large matrices, their memory reused by every block
    scores_of = KeyScores(fast)  # what pooling reads of each attention matrix
    trace: list[dict] = []
    pose: PoseEstimate | None = None
    guide: PoseEstimate | None = None  # the estimate pose-guided matching gates with
    guide_block = 0
    previous: PoseEstimate | None = None
    log_p = None
    pairs = np.zeros((0, 2), np.int64)
    scores = np.zeros((0,), np.float32)
    for t in range(num_blocks):
        start = time.perf_counter()
        entry = {"block": t + 1, "keypoints0": int(len(keep0)), "keypoints1": int(len(keep1))}
        trace.append(entry)
        # Sets only shrink: once pooling can remove nothing from either set, EIMP does what IMP
        # does rather than score, match and estimate for nothing.
        prunes = pooling and (prunable(len(keep0), floor) or prunable(len(keep1), floor))
        is_last = t == num_blocks - 1
        pose_block = t + 1 >= opts.first_pose_block
        # Keep only what pooling reads: per-key scores (EIMP) or nothing (IMP, and the fast path's
        # last block, after which nothing pools; then the fast path never forms the matrices); the
        # full attention matrices are 4 x N^2 floats each, 1 GB apiece at 8k keypoints.
        with _blocks_in(precision, device):
            keep = scores_of if prunes and not (fast and is_last) else None
            x0, x1, attention = model.block(t, x0, x1, keep, fast, workspace)
        x0, x1 = x0.float(), x1.float()

        if not (prunes or is_last or pose_block):
            # Nothing reads this block's matches: IMP skips its Sinkhorn (half a block's time).
            entry["time_s"] = time.perf_counter() - start
            continue
        # log_p lives in the workspace: the next block's assignment overwrites it, and nothing
        # reads a block's assignment after the next one is made.
        log_p = model.assign(t, x0, x1, fast=fast, workspace=workspace, accumulate=accumulate)
        pairs, scores = _pairs(*mutual_matches(log_p, theta_m))
        entry["matches"] = int(len(pairs))

        estimate = None
        if pose_block or (prunes and not is_last):
            estimate = images.estimate(pairs, keep0, keep1, ransac_px, opts.ransac_confidence)
            entry["inliers"] = int(estimate.geometry.num_inliers) if estimate.ok else 0
            pose = estimate if estimate.ok else pose
            if _guides_better(estimate, guide, opts.guide_with):
                guide, guide_block = estimate, t + 1
        converged = False
        if pose_block and estimate is not None:
            converged = _pose_has_converged(previous, estimate, opts, entry)
            previous = estimate if estimate.R is not None else None

        if prunes and not converged and not is_last:
            ratio = 1.0
            if opts.pose_uncertainty:
                ratio = estimate.geometry.inlier_ratio if estimate is not None and estimate.ok else 0.0
            sel0, sel1 = adaptive_pooling(log_p, attention, theta_m * ratio, floor,
                                          opts.pool_candidates)
            x0, keep0 = _pool(x0, keep0, sel0)
            x1, keep1 = _pool(x1, keep1, sel1)
        entry["time_s"] = time.perf_counter() - start
        if converged:
            break

    if log_p is None:
        return LoopOutcome(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), None, trace, ["no_keypoints"])
    flags = [] if pose is not None else ["no_pose"]
    if pose is not None and pose.from_prior:
        flags.append("early_stop_used_pinhole_prior")

    # Pose-guided matching on the keypoints still in play, with the last (or best-supported) F.
    if opts.pose_guided and guide is not None:  # a guide always has an F (_guides_better)
        start = time.perf_counter()
        cur0 = torch.from_numpy(feats0.keypoints).to(device)[keep0]
        cur1 = torch.from_numpy(feats1.keypoints).to(device)[keep1]
        gate = opts.guided_threshold * max(*feats0.image_size, *feats1.image_size)
        pairs, scores = _pairs(*pose_guided_matches(log_p, cur0, cur1, guide.geometry.F, gate, theta_m,
                                                    opts.guided_renormalize, fast, workspace, accumulate))
        trace.append({"stage": "pose_guided", "gated_by_block": guide_block, "matches": int(len(pairs)),
                      "time_s": time.perf_counter() - start})

    matches = np.stack([keep0.cpu().numpy()[pairs[:, 0]], keep1.cpu().numpy()[pairs[:, 1]]], 1).astype(np.int64)
    return LoopOutcome(matches.reshape(-1, 2), scores, pose, trace, flags)
