"""Options of the test-time procedure (the network's own settings are in IMPConfig)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from .. import ImpError

MODES = ("imp", "eimp")
GUIDES = ("most_inliers", "last")
CANDIDATES = ("best_match", "matchability")


@dataclass
class MatcherOptions:
    """How matching runs. Each paper component can be switched off alone (for ablations)."""

    features: str = "rootsift"
    mode: str = "imp"  # "imp" or "eimp" (adds adaptive pooling)
    max_keypoints: int = 2048
    resize: int | None = 1024
    device: str = "cpu"
    threads: int | None = None
    num_blocks: int | None = None  # T; None = all trained blocks
    match_threshold: float | None = None  # theta_m; None = the model's
    early_stop: bool = True
    pose_threshold_deg: float = 1.5  # theta_P
    first_pose_block: int = 3  # poses are estimated after this block (1-based) and later
    # The stop test only fires on a pose with at least this many inliers (0: the paper's test).
    # Two poses from a handful of inliers can agree and both be wrong. With guide_with below it
    # lifted held-out pose AUC@10 by 1.4 (IMP) and 1.3 (EIMP) points (weights/MODEL_CARD.md).
    min_stop_inliers: int = 30
    pose_guided: bool = True
    # Sampson gate of pose-guided matching as a fraction of the long image side:
    # 8 px at 640 px (DESIGN pilot), i.e. 12.8 px at 1024 px (the paper's 12 px).
    guided_threshold: float = 8.0 / 640.0
    # Sinkhorn iterations on the gated assignment (0: the paper's plain mask). 10 lifted pose
    # AUC@10 on held-out synthetic pairs from 38.7 to 39.9 (weights/MODEL_CARD.md).
    guided_renormalize: int = 10
    # Which block estimate gates pose-guided matching: "last" (the paper) or "most_inliers"
    # (when the pose has not settled, the last block's is not the best supported one).
    guide_with: str = "most_inliers"
    pooling: bool | None = None  # None = on for eimp, off for imp
    pose_uncertainty: bool = True  # scale theta_m by the inlier ratio when pooling
    # Sets this small are not pruned. DESIGN.md says 256; 512 raised EIMP's held-out pose AUC@10
    # from 38.2 to 38.6 (no set down by more than 0.7) at the same speed at 2k+ keypoints,
    # where sets stay larger (weights/MODEL_CARD.md).
    min_pool_keypoints: int = 512
    # Pooling candidates: "best_match" (the paper's matched keypoints: best-partner probability
    # >= theta_m * r) or "matchability" (1 - dustbin probability, DESIGN.md's reading). At 2k
    # keypoints best_match ran at 0.54x IMP-all against 0.81x, with pose AUC@10 within 1 point of
    # IMP on every dev pose set (README, Performance).
    pool_candidates: str = "best_match"
    # Robust estimator threshold in px for an image whose long side is 640 px, scaled with
    # the image size (SuperGlue's protocol uses 1 px at 640 px).
    ransac_threshold: float = 1.0
    ransac_confidence: float = 0.9999

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ImpError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.max_keypoints < 1:
            raise ImpError("max_keypoints must be at least 1")
        if self.resize is not None and self.resize < 0:
            raise ImpError("resize must be positive (or 0 for no resizing)")
        if self.num_blocks is not None and self.num_blocks < 1:
            raise ImpError("num_blocks must be at least 1")
        if self.pool_candidates not in CANDIDATES:
            raise ImpError(f"pool_candidates must be one of {', '.join(CANDIDATES)}")
        if self.min_pool_keypoints < 0:
            raise ImpError("min_pool_keypoints must be at least 0")
        if self.guide_with not in GUIDES:
            raise ImpError(f"guide_with must be one of {', '.join(GUIDES)}")
        if self.min_stop_inliers < 0:
            raise ImpError("min_stop_inliers must be at least 0")
        if self.first_pose_block < 1:
            raise ImpError("first_pose_block must be at least 1")

    @classmethod
    def check_names(cls, names) -> None:
        """ImpError naming any of `names` that is not an option (not a TypeError from __init__)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(names) - known)
        if unknown:
            raise ImpError(f"unknown matcher option {', '.join(unknown)}; choose from {', '.join(sorted(known))}")

    def theta_m(self, model_threshold: float) -> float:
        """The match threshold in force: this option's, or else the model's."""
        return model_threshold if self.match_threshold is None else self.match_threshold

    @property
    def use_pooling(self) -> bool:
        return self.mode == "eimp" if self.pooling is None else self.pooling

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
