"""The test-time loop of IMP / EIMP: block, match, estimate the pose, stop or prune, repeat.

Then pose-guided matching with the F of the guide estimate (the paper, "Iterations at test
time"); the Matcher makes the final robust estimate. `run_loop` reads as that procedure: each
stage is one method of `_Loop`, and `_BlockPlan` names what a block must do.

The loop talks to the network through three methods only (`LoopNetwork`): `encode`, `block`
and `assign`. What `encode` returns is the network's per-image state (`ImageState`): IMP's is
one feature tensor (1, N, D); a network that carries more per keypoint (LightGlue's rotary
encodings) returns a tuple of tensors. Pooling selects keypoints along axis -2 of every tensor
in it (`select_keypoints`), the one place that knows the state's layout.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, TypeVar, Union

import numpy as np
import torch

from ..devices import resolve_precision
from ..features.base import Features
from ..geometry.epipolar import sampson_band_torch
from ..geometry.pose import pose_change
from ..models.imp import BlockAttention, KeyScores
from ..models.pooling import adaptive_pooling, prunable
from ..models.sinkhorn import mutual_matches, sinkhorn
from ..models.workspace import Workspace
from .geometry import PoseEstimate, estimate_pose, ransac_threshold_px
from .options import MatcherOptions
from .trace import BlockEntry, PoseGuidedEntry, TraceEntry


@dataclass
class LoopOutcome:
    """What the loop hands back: matches in ORIGINAL keypoint indices, and the trace."""

    matches: np.ndarray  # (M, 2) int64
    scores: np.ndarray  # (M,) float32
    pose: PoseEstimate | None
    iterations: list[TraceEntry] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)


#: A network's per-image state between blocks: one tensor, or a tuple of them, each with the
#: keypoints on axis -2 (IMP: features (1, N, D); LightGlue's adds its encodings (2, 1, 1, N, d)).
ImageState = Union[torch.Tensor, tuple[torch.Tensor, ...]]
#: One network's state type (IMP's: a Tensor); its blocks take back only what its `encode` gives.
State = TypeVar("State", bound=ImageState)


class LoopNetwork(Protocol[State]):
    """What the loop needs of a network (`models.imp.IMP` and `models.lightglue.LightGlue` are
    two): three methods and a config with `num_blocks`, `match_threshold` and `transport`
    (whether the assignment is a Sinkhorn transport plan). Pure: no state between calls."""

    config: Any

    def parameters(self) -> Iterator[torch.nn.Parameter]: ...

    def encode(self, kpts: torch.Tensor, scores: torch.Tensor, descriptors: torch.Tensor,
               size: torch.Tensor) -> State:
        """The state block 0 reads: keypoints (1, N, 2) px, scores (1, N), descriptors (1, N, D), size (1, 2)."""

    def block(self, index: int, x0: State, x1: State, reduce: KeyScores | None, fast: bool,
              workspace: Workspace) -> tuple[State, State, BlockAttention]:
        """Block `index` on both states; the attention, reduced by `reduce` (None: not kept), feeds pooling."""

    def assign(self, index: int, x0: State, x1: State, *, fast: bool, workspace: Workspace,
               accumulate: torch.dtype) -> torch.Tensor:
        """The log assignment (1, m+1, n+1) of block `index`, dustbins last."""


def select_keypoints(state: ImageState, indices: torch.Tensor) -> ImageState:
    """The state of the keypoints `indices` (into the current set) only."""
    if isinstance(state, torch.Tensor):
        return state.index_select(-2, indices)
    return tuple(part.index_select(-2, indices) for part in state)


def _float32(state: ImageState) -> ImageState:
    """A state as float32 (a block under bf16 autocast hands back bf16)."""
    if isinstance(state, torch.Tensor):
        return state.float()
    return tuple(part.float() for part in state)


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
#: the same matches, correct matches, blocks and pose error (docs/performance.md), and so did the 204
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




def _pose_has_converged(previous: PoseEstimate | None, estimate: PoseEstimate,
                        opts: MatcherOptions) -> tuple[bool, float | None]:
    """The paper's stop test: R and t moved less than theta_P since the previous block.

    Returns (stop, the change in degrees; None where either pose has no R)."""
    if previous is None or previous.R is None or previous.t is None or estimate.R is None or estimate.t is None:
        return False, None
    d_rot, d_trans = pose_change(previous.R, previous.t, estimate.R, estimate.t)
    change = float(max(d_rot, d_trans))
    supported = estimate.geometry.num_inliers >= opts.min_stop_inliers
    return opts.early_stop and supported and change < opts.pose_threshold_deg, change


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


@dataclass(frozen=True)
class _BlockPlan:
    """What block `index` (0-based) must do, decided before it runs.

    The paper matches and estimates after every block; this loop skips what nothing reads.
    """

    index: int
    last: bool  # the last block: its matches are the loop's
    pose: bool  # from opts.first_pose_block on: estimate the pose and test for a stop
    prunes: bool  # EIMP, while pooling can still remove a keypoint from either set (sets only shrink)
    fast: bool

    @property
    def keeps_key_scores(self) -> bool:
        """Keep what pooling reads of the attention. The fast path's last block keeps nothing:
        nothing pools after it, and then it never forms the 4 x N^2 matrices (1 GB each at 8k)."""
        return self.prunes and not (self.fast and self.last)

    @property
    def matches(self) -> bool:
        """Assign and match: IMP skips the Sinkhorn (half a block's time) of blocks nothing reads."""
        return self.prunes or self.last or self.pose

    @property
    def estimates(self) -> bool:
        """Estimate a pose: for the stop test, or for pose uncertainty's threshold before pooling."""
        return self.pose or self.pools

    @property
    def pools(self) -> bool:
        """Pool after this block (unless it stops the loop)."""
        return self.prunes and not self.last


@dataclass
class _LoopState:
    """What carries from one block to the next."""

    x0: ImageState  # the network's per-image state of the keypoints still in play
    x1: ImageState
    keep0: torch.Tensor  # maps from the current (possibly pruned) keypoint sets to the original indices
    keep1: torch.Tensor
    log_p: torch.Tensor | None = None  # the last assignment (in the workspace: the next one overwrites it)
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # its matches, current indices
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    pose: PoseEstimate | None = None  # the latest estimate that succeeded
    previous: PoseEstimate | None = None  # the estimate the stop test compares with
    guide: PoseEstimate | None = None  # the estimate pose-guided matching gates with
    guide_block: int = 0
    trace: list[TraceEntry] = field(default_factory=list)


class _Loop:
    """One call of `run_loop`: its constants, and one method per stage of the procedure."""

    def __init__(self, network: LoopNetwork, feats0: Features, feats1: Features, opts: MatcherOptions,
                 K0: np.ndarray | None, K1: np.ndarray | None, precision: torch.dtype | None):
        self.network, self.opts = network, opts
        self.device = next(network.parameters()).device
        cfg = network.config
        self.fast = opts.kernels != "reference"
        self.precision = precision or resolve_precision(opts.precision, self.device)
        self.accumulate = SINKHORN_KERNEL
        self.theta_m = opts.theta_m(cfg.match_threshold)
        self.num_blocks = min(opts.num_blocks or cfg.num_blocks, cfg.num_blocks)
        self.images = _Images(feats0, feats1, K0, K1)
        self.ransac_px = ransac_threshold_px(feats0.image_size, feats1.image_size, opts.ransac_threshold)
        self.floor = opts.min_pool_keypoints  # pooling keeps sets of this size or fewer whole
        self.workspace = Workspace()  # this call's large matrices, their memory reused by every block
        self.key_scores = KeyScores(self.fast)  # what pooling reads of each attention matrix

    def start(self) -> _LoopState:
        """Encode both keypoint sets; every keypoint in play."""
        f0, f1 = self.images.feats0, self.images.feats1
        x0 = self.network.encode(*_to_tensors(f0, self.device))
        x1 = self.network.encode(*_to_tensors(f1, self.device))
        return _LoopState(x0, x1, torch.arange(len(f0), device=self.device), torch.arange(len(f1), device=self.device))

    def plan(self, t: int, state: _LoopState) -> _BlockPlan:
        prunes = self.opts.use_pooling and (prunable(len(state.keep0), self.floor)
                                            or prunable(len(state.keep1), self.floor))
        return _BlockPlan(t, t == self.num_blocks - 1, t + 1 >= self.opts.first_pose_block, prunes, self.fast)

    def run_block(self, state: _LoopState, plan: _BlockPlan) -> BlockAttention:
        """The network's block `plan.index`; hands back its attention for pooling."""
        reduce = self.key_scores if plan.keeps_key_scores else None
        with _blocks_in(self.precision, self.device):
            x0, x1, attention = self.network.block(plan.index, state.x0, state.x1, reduce, self.fast, self.workspace)
        state.x0, state.x1 = _float32(x0), _float32(x1)
        return attention

    def assign_and_match(self, state: _LoopState, plan: _BlockPlan, entry: BlockEntry) -> None:
        """The block's assignment and its mutual matches above theta_m."""
        state.log_p = self.network.assign(plan.index, state.x0, state.x1, fast=self.fast, workspace=self.workspace,
                                          accumulate=self.accumulate)
        state.pairs, state.scores = _pairs(*mutual_matches(state.log_p, self.theta_m))
        entry.matches = int(len(state.pairs))

    def estimate_pose(self, state: _LoopState, entry: BlockEntry) -> PoseEstimate:
        """Robust pose of the block's matches; it may become the pose and the guide."""
        estimate = self.images.estimate(state.pairs, state.keep0, state.keep1, self.ransac_px,
                                        self.opts.ransac_confidence)
        entry.inliers = int(estimate.geometry.num_inliers) if estimate.ok else 0
        if estimate.ok:
            state.pose = estimate
        if _guides_better(estimate, state.guide, self.opts.guide_with):
            state.guide, state.guide_block = estimate, entry.block
        return estimate

    def stop_test(self, state: _LoopState, estimate: PoseEstimate, entry: BlockEntry) -> bool:
        """Has the pose converged since the previous block's?"""
        converged, entry.pose_change_deg = _pose_has_converged(state.previous, estimate, self.opts)
        state.previous = estimate if estimate.R is not None else None
        return converged

    def pool(self, state: _LoopState, attention: BlockAttention, estimate: PoseEstimate | None) -> None:
        """EIMP's adaptive pooling: drop the keypoints it does not select, from the state and the maps."""
        ratio = 1.0
        if self.opts.pose_uncertainty:
            ratio = estimate.geometry.inlier_ratio if estimate is not None and estimate.ok else 0.0
        assert state.log_p is not None  # a block that pools has matched
        sel0, sel1 = adaptive_pooling(state.log_p, attention, self.theta_m * ratio, self.floor,
                                      self.opts.pool_candidates)
        if len(sel0) < len(state.keep0):
            state.x0, state.keep0 = select_keypoints(state.x0, sel0), state.keep0[sel0]
        if len(sel1) < len(state.keep1):
            state.x1, state.keep1 = select_keypoints(state.x1, sel1), state.keep1[sel1]

    def pose_guided(self, state: _LoopState) -> PoseGuidedEntry | None:
        """Match again on the last assignment, gated by the guide's F (None: no guide, or switched off)."""
        if not self.opts.pose_guided or state.guide is None or state.log_p is None:
            return None
        f0, f1 = self.images.feats0, self.images.feats1
        start = time.perf_counter()
        cur0 = torch.from_numpy(f0.keypoints).to(self.device)[state.keep0]
        cur1 = torch.from_numpy(f1.keypoints).to(self.device)[state.keep1]
        gate = self.opts.guided_threshold * max(*f0.image_size, *f1.image_size)
        # Transport again inside the band only where the assignment is a transport plan: LightGlue's
        # entries are each pair's own probability (dual softmax x matchability), which the mask
        # leaves as they are (docs/ARCHITECTURE.md, "LightGlue under IMP's procedure").
        renormalize = self.opts.guided_renormalize if self.network.config.transport else 0
        # A guide always has an F (_guides_better takes only estimates that succeeded).
        assert state.guide.geometry.F is not None
        state.pairs, state.scores = _pairs(*pose_guided_matches(
            state.log_p, cur0, cur1, state.guide.geometry.F, gate, self.theta_m, renormalize,
            self.fast, self.workspace, self.accumulate))
        return PoseGuidedEntry(state.guide_block, int(len(state.pairs)), time.perf_counter() - start)

    def outcome(self, state: _LoopState) -> LoopOutcome:
        """The matches in original keypoint indices, the pose, the trace and the flags."""
        if state.log_p is None:
            return LoopOutcome(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), None, state.trace,
                               ["no_keypoints"])
        flags = [] if state.pose is not None else ["no_pose"]
        if state.pose is not None and state.pose.from_prior:
            flags.append("early_stop_used_pinhole_prior")
        pairs = state.pairs
        matches = np.stack([state.keep0.cpu().numpy()[pairs[:, 0]], state.keep1.cpu().numpy()[pairs[:, 1]]], 1)
        return LoopOutcome(matches.astype(np.int64).reshape(-1, 2), state.scores, state.pose, state.trace, flags)


@torch.no_grad()
def run_loop(
    model: LoopNetwork,
    feats0: Features,
    feats1: Features,
    opts: MatcherOptions,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    precision: torch.dtype | None = None,
) -> LoopOutcome:
    """Blocks until the pose converges (or the last block), then pose-guided matching.

    Per block: run it; then, where something reads them, assign and match, estimate the pose,
    test for a stop, and (EIMP) pool. precision: what the blocks run in (default: opts.precision
    resolved for the device). Under bf16 only the blocks autocast; the assignment scores,
    Sinkhorn, pooling's scores and the poses stay float32. Sinkhorn's kernel is SINKHORN_KERNEL
    under either.
    """
    loop = _Loop(model, feats0, feats1, opts, K0, K1, precision)
    state = loop.start()
    for t in range(loop.num_blocks):
        started = time.perf_counter()
        plan = loop.plan(t, state)
        entry = BlockEntry(t + 1, int(len(state.keep0)), int(len(state.keep1)))
        state.trace.append(entry)
        attention = loop.run_block(state, plan)
        converged = False
        if plan.matches:
            loop.assign_and_match(state, plan, entry)
            estimate = loop.estimate_pose(state, entry) if plan.estimates else None
            converged = plan.pose and estimate is not None and loop.stop_test(state, estimate, entry)
            if plan.pools and not converged:
                loop.pool(state, attention, estimate)
        entry.time_s = time.perf_counter() - started
        if converged:
            break
    guided = loop.pose_guided(state)
    if guided is not None:
        state.trace.append(guided)
    return loop.outcome(state)
