"""From a cached pair to a fixed-size training sample with a varied number of true matches."""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.epipolar import essential_from_pose, fundamental_from_essential


def sample_keypoints(
    pair: dict[str, np.ndarray], num_keypoints: int, rng: np.random.Generator, min_matches: int = 32,
    max_matches: int = 256,
) -> dict[str, np.ndarray] | None:
    """`pair` as `impcli.datasets.cache.CachedPairs` gives it. Pick `num_keypoints` per image, keeping between min_matches and max_matches GT matches.

    The authors sample 32..512 inliers of 1024 points: pairs with many inliers help convergence,
    pairs with few teach hard cases. Returns None when the pair has too few keypoints.
    """
    n0, n1 = len(pair["keypoints0"]), len(pair["keypoints1"])
    if n0 < num_keypoints or n1 < num_keypoints:
        return None
    gt = pair["matches"].astype(np.int64)
    available = len(gt)  # GT matches are one-to-one
    # Enough non-matched keypoints must remain to fill each image up to num_keypoints.
    need = max(0, num_keypoints - (n0 - available), num_keypoints - (n1 - available))
    hi = min(available, num_keypoints, max(max_matches, need))
    lo = min(max(min_matches, need), hi)
    k = int(rng.integers(lo, hi + 1)) if hi > 0 else 0
    keep_gt = gt[rng.permutation(available)[:k]]

    def pick(n: int, chosen: np.ndarray, matched_all: np.ndarray) -> np.ndarray:
        # Fill with keypoints that are not part of any GT match, so the kept count is exact.
        rest = np.setdiff1d(np.arange(n), matched_all, assume_unique=False)
        fill = rng.choice(rest, size=num_keypoints - len(chosen), replace=False)
        index = np.concatenate([chosen, fill])
        return index[rng.permutation(len(index))]

    index0 = pick(n0, keep_gt[:, 0], gt[:, 0])
    index1 = pick(n1, keep_gt[:, 1], gt[:, 1])

    # Old index -> new position; GT matches survive only where both ends were kept.
    pos0 = np.full(n0, -1)
    pos0[index0] = np.arange(num_keypoints)
    pos1 = np.full(n1, -1)
    pos1[index1] = np.arange(num_keypoints)
    matches = np.stack([pos0[keep_gt[:, 0]], pos1[keep_gt[:, 1]]], 1) if k else np.zeros((0, 2), np.int64)

    unmatched0 = pair["unmatched0"][index0].copy()
    unmatched1 = pair["unmatched1"][index1].copy()
    return {
        "keypoints0": pair["keypoints0"][index0].astype(np.float32),
        "keypoints1": pair["keypoints1"][index1].astype(np.float32),
        "scores0": pair["scores0"][index0].astype(np.float32),
        "scores1": pair["scores1"][index1].astype(np.float32),
        "descriptors0": pair["descriptors0"][index0].astype(np.float32),
        "descriptors1": pair["descriptors1"][index1].astype(np.float32),
        "size0": np.asarray(pair["image_size0"], np.float32),
        "size1": np.asarray(pair["image_size1"], np.float32),
        "gt_matches": matches.astype(np.int64),
        "unmatched0": unmatched0.astype(bool),
        "unmatched1": unmatched1.astype(bool),
        "F": fundamental_from_essential(
            essential_from_pose(pair["R"], pair["t"]), pair["K0"], pair["K1"]
        ).astype(np.float32),
    }


def collate(samples: list[dict[str, np.ndarray]], device: torch.device | str = "cpu") -> dict:
    """Stack fixed-size fields; keep per-pair GT matches as a list (their counts differ)."""
    batch: dict = {}
    for key in samples[0]:
        values = [torch.from_numpy(np.ascontiguousarray(s[key])) for s in samples]
        batch[key] = [v.to(device) for v in values] if key == "gt_matches" else torch.stack(values).to(device)
    return batch
