"""Camera pairs: intrinsics and two poses inside a scene, within a range of baselines and rotations."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import UP, Camera, Plane, Scene, unit


def look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R_w, t_w) for a camera at ``centre`` looking at ``target``, rolled."""
    z = unit(target - centre)
    x = np.cross(z, UP)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down
        x = np.array([1.0, 0.0, 0.0])
    x = unit(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    roll_m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R_w = roll_m @ np.stack([x, y, z])
    return R_w, -R_w @ centre


def _random_intrinsics(rng: np.random.Generator, w: int, h: int, focal: float | None = None) -> np.ndarray:
    f = focal if focal is not None else rng.uniform(0.7, 1.5) * w
    fy = f * rng.uniform(0.99, 1.01)
    cx = (w - 1) / 2 + rng.normal(0.0, 0.015 * w)
    cy = (h - 1) / 2 + rng.normal(0.0, 0.015 * h)
    return np.array([[f, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _inside_solid(p: np.ndarray, solids, margin: float) -> bool:
    for centre, rot, half in solids:
        local = rot.T @ (p - centre)
        if np.all(np.abs(local) < half + margin):
            return True
    return False


def _valid_centre(scene: Scene, p: np.ndarray) -> bool:
    if scene.bounds is not None:
        lo, hi = scene.bounds
        if np.any(p < lo + 0.25) or np.any(p > hi - 0.25):
            return False
    return not _inside_solid(p, scene.solids, 0.25)


def _random_point_on(rng: np.random.Generator, plane: Plane, shrink: float = 0.8) -> np.ndarray:
    a, b = rng.uniform(-shrink, shrink, 2)
    return plane.centre + a * plane.half_u * plane.axis_u + b * plane.half_v * plane.axis_v


@dataclass(frozen=True)
class CameraRange:
    """How far apart the two cameras of a pair are drawn.

    baseline: (low, high) of the camera distance as a fraction of the distance to the
    looked-at point, drawn log-uniformly; max_rotation_deg: pairs rotated more are re-drawn;
    gaze_offset: spread (standard deviation per axis, as a fraction of that distance) of the
    point the second camera looks at around the first camera's. It sets how far the common
    structure moves across the image between the views: real wide-baseline pairs often show
    it near one border in one view and near the other border in the other.
    The defaults span small to wide baselines; a wide-baseline set raises ``low``.
    """

    baseline: tuple[float, float] = (0.05, 0.8)
    max_rotation_deg: float = 45.0
    gaze_offset: float = 0.08

    def __post_init__(self) -> None:
        low, high = self.baseline
        if not 0 < low <= high:
            raise ValueError(f"baseline range must satisfy 0 < low <= high, got {self.baseline}")
        if not 0 < self.max_rotation_deg <= 180:
            raise ValueError(f"max_rotation_deg must be in (0, 180], got {self.max_rotation_deg}")
        if not 0 <= self.gaze_offset <= 1:
            raise ValueError(f"gaze_offset must be in [0, 1], got {self.gaze_offset}")


def _first_camera_centre(rng: np.random.Generator, scene: Scene) -> np.ndarray:
    if scene.kind == "room":
        assert scene.bounds is not None  # a room scene has walls (layouts._room_scene)
        lo, hi = scene.bounds
        return np.array([rng.uniform(lo[0] + 0.5, hi[0] - 0.5), -rng.uniform(1.0, 1.9), rng.uniform(lo[2] + 0.5, hi[2] - 0.5)])
    if scene.kind == "boxes":
        r, phi = rng.uniform(2.0, 5.5), rng.uniform(-np.pi, np.pi)
        return np.array([r * math.sin(phi), -rng.uniform(0.4, 2.5), r * math.cos(phi)])
    return rng.normal(0.0, 0.3, 3)


def _sample_cameras(rng: np.random.Generator, scene: Scene, w: int, h: int,
                    cameras: CameraRange = CameraRange()) -> tuple[Camera, Camera] | None:
    c0 = _first_camera_centre(rng, scene)
    if not _valid_centre(scene, c0):
        return None
    target = _random_point_on(rng, scene.planes[scene.targets[int(rng.integers(len(scene.targets)))]])
    dist = float(np.linalg.norm(target - c0))
    if dist < 1.0:
        return None
    K0 = _random_intrinsics(rng, w, h)
    K1 = _random_intrinsics(rng, w, h, float(np.clip(K0[0, 0] * math.exp(rng.normal(0.0, 0.15)), 0.7 * w, 1.5 * w)))
    view = (target - c0) / dist
    # Baseline: mostly sideways and vertical, some forward/backward motion.
    lateral = rng.standard_normal(3)
    lateral -= view * np.dot(lateral, view)
    direction = unit(unit(lateral) + view * rng.normal(0.0, 0.4))
    low, high = cameras.baseline
    baseline = dist * math.exp(rng.uniform(math.log(low), math.log(high)))
    c1 = c0 + baseline * direction
    if not _valid_centre(scene, c1):
        return None
    target1 = target + rng.normal(0.0, cameras.gaze_offset * dist, 3)
    roll0 = float(np.clip(rng.normal(0.0, np.radians(8)), -np.radians(25), np.radians(25)))
    roll1 = roll0 + float(np.clip(rng.normal(0.0, np.radians(12)), -np.radians(30), np.radians(30)))
    cam0 = Camera(K0, *look_at(c0, target, roll0))
    cam1 = Camera(K1, *look_at(c1, target1, roll1))
    R = cam1.R_w @ cam0.R_w.T
    if rotation_angle(R) > np.radians(cameras.max_rotation_deg):
        return None
    return cam0, cam1


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a rotation matrix, radians."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
