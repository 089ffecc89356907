"""Augmentations of cached pairs that keep the ground truth exact."""

from __future__ import annotations

import numpy as np


def crop_view(pair: dict[str, np.ndarray], view: int, window: np.ndarray) -> dict[str, np.ndarray]:
    """Crop view `view` to `window` = (x, y, width, height) pixels.

    Keypoints outside the window are dropped, the rest move by (-x, -y); the principal point
    moves with them, so the pose and every kept GT match stay exact. Matches whose keypoint in
    this view was dropped are dropped too.
    """
    x, y, w, h = (float(v) for v in window)
    kpts = pair[f"keypoints{view}"]
    inside = (kpts[:, 0] >= x) & (kpts[:, 0] < x + w) & (kpts[:, 1] >= y) & (kpts[:, 1] < y + h)
    keep = np.flatnonzero(inside)
    new_index = np.full(len(kpts), -1)
    new_index[keep] = np.arange(len(keep))

    out = dict(pair)
    for key in ("scores", "descriptors", "unmatched"):
        out[f"{key}{view}"] = pair[f"{key}{view}"][keep]
    out[f"keypoints{view}"] = kpts[keep] - np.array([x, y], kpts.dtype)
    out[f"image_size{view}"] = np.array([w, h], dtype=np.asarray(pair[f"image_size{view}"]).dtype)
    K = np.array(pair[f"K{view}"], np.float64)
    K[0, 2] -= x
    K[1, 2] -= y
    out[f"K{view}"] = K

    matches = pair["matches"]
    mapped = new_index[matches[:, view]]
    kept = mapped >= 0
    matches = matches[kept].copy()
    matches[:, view] = mapped[kept]
    out["matches"] = matches
    return out


def random_window(size: np.ndarray, min_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A window of the image's aspect, min_fraction..1 of its side, placed uniformly at random.

    Whole pixels, so the crop is one a user could make.
    """
    width, height = (float(v) for v in size)
    fraction = rng.uniform(min_fraction, 1.0)
    w, h = round(width * fraction), round(height * fraction)
    x = int(rng.integers(0, int(width) - w + 1))
    y = int(rng.integers(0, int(height) - h + 1))
    return np.array([x, y, w, h], np.float64)


def random_crop(pair: dict[str, np.ndarray], min_fraction: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Crop each view independently to a random window.

    Synthetic cameras look at nearly the same point, so the overlap sits near the centre of both
    images and the network can learn to match by position (weights/MODEL_CARD.md, Training recipe).
    Independent crops move the overlap around each image, as real wide-baseline pairs do.
    """
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction}")
    for view in (0, 1):
        pair = crop_view(pair, view, random_window(pair[f"image_size{view}"], min_fraction, rng))
    return pair
