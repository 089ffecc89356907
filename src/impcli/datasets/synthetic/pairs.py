"""A synthetic pair: scenes and cameras drawn until the views overlap enough, then rendered."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import CameraRange, _sample_cameras
from .layouts import SCENE_KINDS, _boxes_scene, _floating_scene, _room_scene
from .photometric import _perturb_lighting, camera_response
from .render import rasterise, render_view
from .textures import TextureBank
from .types import Camera, Scene, SyntheticPair


def _covisibility(scene: Scene, cam0: Camera, cam1: Camera, w: int, h: int, scale: float = 0.25) -> tuple[float, float, float]:
    """(covisible fraction of view 0, of view 1, non-planar fraction), on downscaled views."""
    c0, c1 = cam0.scaled(scale), cam1.scaled(scale)
    ws, hs = max(8, round(w * scale)), max(8, round(h * scale))
    inv0, ids0, _ = rasterise(scene.planes, c0, ws, hs)
    inv1, ids1, _ = rasterise(scene.planes, c1, ws, hs)
    if (ids0 < 0).mean() > 0.05 or (ids1 < 0).mean() > 0.05:
        return 0.0, 0.0, 0.0
    R = cam1.R_w @ cam0.R_w.T
    t = cam1.t_w - R @ cam0.t_w
    f01, pts0 = _covisible_fraction(inv0, inv1, c0.K, c1.K, R, t)
    f10, _ = _covisible_fraction(inv1, inv0, c1.K, c0.K, R.T, -R.T @ t)
    if len(pts0) < 10:
        return f01, f10, 0.0
    # Non-planarity: how much of the covisible 3D structure lies off its best-fit plane.
    mean = pts0.mean(axis=0)
    _, _, vt = np.linalg.svd(pts0 - mean, full_matrices=False)
    resid = np.abs((pts0 - mean) @ vt[2])
    nonplanar = float((resid > 0.05 * np.median(pts0[:, 2])).mean())
    return f01, f10, nonplanar


def _covisible_fraction(inv0, inv1, K0, K1, R, t) -> tuple[float, np.ndarray]:
    h, w = inv0.shape
    ys, xs = np.nonzero(inv0 > 0)
    z = 1.0 / inv0[ys, xs]
    X0 = (np.linalg.inv(K0) @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * z
    X1 = R @ X0 + t[:, None]
    p = K1 @ X1
    ok = p[2] > 1e-6
    u = np.round(p[0] / np.where(ok, p[2], 1)).astype(int)
    v = np.round(p[1] / np.where(ok, p[2], 1)).astype(int)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < inv1.shape[0])
    vis = np.zeros_like(ok)
    d1 = inv1[np.clip(v, 0, inv1.shape[0] - 1), np.clip(u, 0, w - 1)]
    vis[ok] = np.abs(d1[ok] * X1[2, ok] - 1.0) < 0.03
    return float(vis.sum()) / max(inv0.size, 1), X0[:, vis].T


def generate_pair(seed: int, texture_dir: str | Path | TextureBank | None = None,
                  size: tuple[int, int] = (640, 480), min_overlap: float = 0.3,
                  kind: str | None = None, cameras: CameraRange = CameraRange()) -> SyntheticPair:
    """Render a reproducible synthetic pair: the same seed and texture folder give the same pair.

    ``size`` is (width, height). Scenes and cameras are re-drawn until both views are filled,
    at least ``min_overlap`` of each view is covisible and the covisible structure is not a
    single plane (so F is well defined). ``kind`` forces one of :data:`SCENE_KINDS`;
    ``cameras`` sets the range of baselines and rotations. ``texture_dir`` None draws
    procedural textures only (see :class:`TextureBank`).
    """
    w, h = size
    bank = texture_dir if isinstance(texture_dir, TextureBank) else TextureBank(texture_dir)
    rng = np.random.default_rng(seed)
    for _ in range(50):
        scene_kind = kind if kind is not None else SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
        builder = {"room": _room_scene, "boxes": _boxes_scene, "floating": _floating_scene}[scene_kind]
        scene = builder(rng, bank, focal_hint=1.1 * w)
        for _ in range(20):
            cams = _sample_cameras(rng, scene, w, h, cameras)
            if cams is None:
                continue
            f01, f10, nonplanar = _covisibility(scene, *cams, w, h)
            if min(f01, f10) >= min_overlap and nonplanar >= 0.1:
                return _render_pair(rng, scene, *cams, w, h, seed)
    raise RuntimeError(f"seed {seed}: no valid camera pair found")


def _render_pair(rng: np.random.Generator, scene: Scene, cam0: Camera, cam1: Camera, w: int, h: int,
                 seed: int) -> SyntheticPair:
    light1 = _perturb_lighting(rng, scene.lighting)
    lin0, depth0 = render_view(scene, cam0, w, h, scene.lighting, rng)
    lin1, depth1 = render_view(scene, cam1, w, h, light1, rng)
    img0 = camera_response(rng, lin0)
    img1 = camera_response(rng, lin1)
    R = cam1.R_w @ cam0.R_w.T
    t = cam1.t_w - R @ cam0.t_w
    return SyntheticPair(img0, img1, depth0, depth1, cam0.K.copy(), cam1.K.copy(), R, t, seed, scene.kind)
