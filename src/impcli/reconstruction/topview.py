"""A top view of a reconstruction: 3D points and cameras seen from above, as a PNG.

"Above" is the cameras' mean up direction (COLMAP cameras look down +z with y pointing
down in the image, so a camera's up is -R[1] in world coordinates): photo collections are
taken mostly upright, so projecting along it gives a floor plan. The view is fitted to
the cameras and the central 98% of the points (a few far outliers must not shrink the rest).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ..visualization.plot import BACKGROUND, INLIER, MUTED, OUTLIER
from .scoring import CameraPose


def _plan_axes(poses: Mapping[str, CameraPose]) -> np.ndarray:
    """Two orthonormal world axes (2, 3) spanning the plane orthogonal to the mean up."""
    up = -np.mean([np.asarray(p.R, np.float64)[1] for p in poses.values()], axis=0)
    up = up / (np.linalg.norm(up) or 1.0)
    # Any vector not parallel to up starts the basis; the mean viewing direction usually is one.
    forward = np.mean([np.asarray(p.R, np.float64)[2] for p in poses.values()], axis=0)
    forward = forward - up * float(forward @ up)
    if np.linalg.norm(forward) < 1e-9:
        forward = np.eye(3)[int(np.argmin(np.abs(up)))] - up * up[int(np.argmin(np.abs(up)))]
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    return np.stack([right, forward])


def top_view(points: np.ndarray, poses: Mapping[str, CameraPose], size: int = 900) -> np.ndarray:
    """An RGB image (size, size, 3): points grey, camera centres red with their viewing direction."""
    image = np.full((size, size, 3), BACKGROUND, np.uint8)
    if not poses:
        return image
    axes = _plan_axes(poses)
    centres = np.array([p.centre for p in poses.values()]) @ axes.T
    directions = np.array([np.asarray(p.R, np.float64)[2] for p in poses.values()]) @ axes.T
    plan = np.asarray(points, np.float64).reshape(-1, 3) @ axes.T
    extent = [centres]
    if len(plan):
        low, high = np.percentile(plan, [1, 99], axis=0)
        extent.append(plan[np.all((plan >= low) & (plan <= high), axis=1)])
    everything = np.concatenate(extent)
    low, high = everything.min(axis=0), everything.max(axis=0)
    span = float(max(high - low)) or 1.0
    margin = 0.06 * size
    scale = (size - 2 * margin) / span
    middle = (low + high) / 2

    def pixels(xy: np.ndarray) -> np.ndarray:
        # Image y grows downwards: flip it so that "forward" points up the page.
        out = (xy - middle) * scale * np.array([1.0, -1.0]) + size / 2
        return np.rint(out).astype(np.int32)

    for x, y in pixels(plan):
        if 0 <= x < size - 1 and 0 <= y < size - 1:
            image[y:y + 2, x:x + 2] = MUTED  # 2 x 2: single pixels vanish when the PNG is scaled down
    length = 0.04 * size
    for centre, direction in zip(pixels(centres), directions):
        d = direction * np.array([1.0, -1.0])
        tip = centre + np.rint(d / (np.linalg.norm(d) or 1.0) * length).astype(np.int32)
        cv2.line(image, tuple(int(v) for v in centre), tuple(int(v) for v in tip), INLIER, 2, cv2.LINE_AA)
        cv2.circle(image, tuple(int(v) for v in centre), 5, OUTLIER, -1, cv2.LINE_AA)
    return image


def write_top_view(model_dir: str | os.PathLike[str], path: str | os.PathLike[str], size: int = 900) -> Path:
    """Read a COLMAP model and write its top view to `path` (PNG)."""
    from .mapping import import_pycolmap, model_poses

    pycolmap = import_pycolmap()
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    points = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    out = Path(path)
    Image.fromarray(top_view(points, model_poses(reconstruction), size)).save(out)
    return out
