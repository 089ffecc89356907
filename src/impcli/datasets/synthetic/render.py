"""Rendering: each plane warped by its plane-induced homography, a z-buffer from the plane equations, shading."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .types import NEAR, Camera, Lighting, Occluder, Plane, Scene


@dataclass
class _PlaneView:
    """A plane as one camera sees it: its image region and affine forms in pixel coordinates.

    With ``c = (A, B, C)`` a form is ``A x + B y + C``: inverse depth, and the in-plane
    coordinates a, b times inverse depth, are all affine in the pixel coordinates.
    """

    index: int
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive)
    inv_depth: np.ndarray
    a_times: np.ndarray
    b_times: np.ndarray
    normal_cam: np.ndarray  # facing the camera
    offset_cam: float  # n_cam . X = offset_cam, > 0


def _plane_view(index: int, plane: Plane, cam: Camera, w: int, h: int) -> _PlaneView | None:
    R, t = cam.R_w, cam.t_w
    corners = plane.corners() @ R.T + t
    poly = _clip_near(corners)
    if len(poly) < 3:
        return None
    uv = poly @ cam.K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    n = R @ plane.normal
    c = R @ plane.centre + t
    d = float(n @ c)
    if abs(d) < 1e-9:  # seen edge-on
        return None
    if d < 0:
        n, d = -n, -d
    Kinv = np.linalg.inv(cam.K)
    # ray(x, y) = Kinv [x, y, 1]; each quantity below is linear in the ray, hence affine in (x, y).
    inv_depth = (n @ Kinv) / d
    u = R @ plane.axis_u
    v = R @ plane.axis_v
    a_times = u @ Kinv - (u @ c) * inv_depth
    b_times = v @ Kinv - (v @ c) * inv_depth
    return _PlaneView(index, (int(x0), int(y0), int(x1), int(y1)), inv_depth, a_times, b_times, n, d)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        pin, qin = p[2] >= NEAR, q[2] >= NEAR
        if pin:
            out.append(p)
        if pin != qin:
            s = (NEAR - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.array(out).reshape(-1, 3)


def _affine_grid(form: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = roi
    xs = np.arange(x0, x1, dtype=np.float32) * np.float32(form[0])
    ys = np.arange(y0, y1, dtype=np.float32) * np.float32(form[1]) + np.float32(form[2])
    return ys[:, None] + xs[None, :]


def rasterise(planes: list[Plane], cam: Camera, w: int, h: int) -> tuple[np.ndarray, np.ndarray, list[_PlaneView]]:
    """Z-buffer of the scene: (inverse depth (h, w) float32, plane ids (h, w) int16 with -1 empty, views)."""
    best = np.zeros((h, w), np.float32)  # inverse depth; 0 means nothing (infinitely far)
    ids = np.full((h, w), -1, np.int16)
    views = []
    for i, plane in enumerate(planes):
        pv = _plane_view(i, plane, cam, w, h)
        if pv is None:
            continue
        x0, y0, x1, y1 = pv.roi
        inv = _affine_grid(pv.inv_depth, pv.roi)
        a = _affine_grid(pv.a_times, pv.roi)
        b = _affine_grid(pv.b_times, pv.roi)
        mask = inv > np.float32(1e-6)
        mask &= np.abs(a) <= plane.half_u * inv
        mask &= np.abs(b) <= plane.half_v * inv
        mask &= inv < np.float32(1.0 / NEAR)
        mask &= inv > best[y0:y1, x0:x1]
        if not mask.any():
            continue
        best[y0:y1, x0:x1][mask] = inv[mask]
        ids[y0:y1, x0:x1][mask] = i
        views.append(pv)
    return best, ids, views


def _texel_homography(plane: Plane, cam: Camera) -> np.ndarray:
    """H mapping texel (s, q, 1) to image pixels (homogeneous)."""
    origin, e_s, e_q = plane.texel_to_world()
    R, t = cam.R_w, cam.t_w
    return cam.K @ np.stack([R @ e_s, R @ e_q, R @ origin + t], axis=1)


def _texture_level(H_img_to_tex: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> float:
    """Median texels per pixel (sqrt of the local area ratio) at the given pixels."""
    p = np.stack([xs, ys, np.ones_like(xs)], axis=0).astype(np.float64)
    q = H_img_to_tex @ p
    w = q[2]
    s, r = q[0] / w, q[1] / w
    # d(s, r)/d(x, y) of a homography: (H_row - value * H_w_row) / w.
    ds = (H_img_to_tex[0, :2, None] - s[None] * H_img_to_tex[2, :2, None]) / w[None]
    dr = (H_img_to_tex[1, :2, None] - r[None] * H_img_to_tex[2, :2, None]) / w[None]
    det = np.abs(ds[0] * dr[1] - ds[1] * dr[0])
    return float(np.sqrt(np.median(det)))


def _shading(pv: _PlaneView, cam: Camera, light: Lighting, inv: np.ndarray, mask: np.ndarray) -> np.ndarray | float:
    """Ambient + key light (Lambertian) with soft cast shadows, on a plane's region of interest."""
    R, t = cam.R_w, cam.t_w
    n = pv.normal_cam
    need_points = light.position is not None or light.occluders
    if need_points:
        x0, y0, x1, y1 = pv.roi
        K = cam.K
        rx = ((np.arange(x0, x1, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0]))[None, :]
        ry = ((np.arange(y0, y1, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1]))[:, None]
        z = np.where(mask, 1.0 / np.maximum(inv, 1e-6), 0.0).astype(np.float32)
        X = (rx * z, ry * z, z)
    if light.position is not None:
        L = R @ light.position + t
        V = [np.float32(L[k]) - X[k] for k in range(3)]
        dist2 = V[0] * V[0] + V[1] * V[1] + V[2] * V[2] + np.float32(1e-6)
        cos = (np.float32(n[0]) * V[0] + np.float32(n[1]) * V[1] + np.float32(n[2]) * V[2]) / np.sqrt(dist2)
        # The normal faces the camera; a light behind the surface gives negative cosine: no key light.
        key = np.maximum(cos, 0.0) * np.minimum(np.float32(light.reference_distance**2) / dist2, 2.5)
        towards = V
    else:
        lc = R @ light.direction
        key = np.float32(max(float(n @ lc), 0.0))
        towards = [np.float32(lc[k]) for k in range(3)]
    if light.occluders:
        lit = np.ones_like(X[0]) if np.ndim(key) == 0 else np.ones_like(key)
        for occ in light.occluders:
            lit *= _occluder_visibility(occ, cam, X, towards, point_light=light.position is not None)
        key = key * lit
    return np.float32(light.ambient) + np.float32(light.intensity) * key


def _occluder_visibility(occ: Occluder, cam: Camera, X, towards, point_light: bool) -> np.ndarray:
    """1 where the key light reaches X, 0 in the occluder's shadow, soft in the penumbra."""
    R, t = cam.R_w, cam.t_w
    no = R @ np.cross(occ.axis_u, occ.axis_v)
    co = R @ occ.centre + t
    uo, vo = R @ occ.axis_u, R @ occ.axis_v
    denom = sum(np.float32(no[k]) * towards[k] for k in range(3))
    denom = np.where(np.abs(denom) < 1e-6, np.float32(1e-6), denom)
    lam = sum(np.float32(no[k]) * (np.float32(co[k]) - X[k]) for k in range(3)) / denom
    Y = [X[k] + lam * towards[k] - np.float32(co[k]) for k in range(3)]
    a = sum(np.float32(uo[k]) * Y[k] for k in range(3))
    b = sum(np.float32(vo[k]) * Y[k] for k in range(3))
    if point_light:  # towards = L - X, so lam is the fraction of the way to the light
        between = (lam > 0) & (lam < 1)
        travel = lam * np.sqrt(sum(towards[k] * towards[k] for k in range(3)))
    else:
        between = lam > 0
        travel = lam
    inside = np.minimum(occ.half_u - np.abs(a), occ.half_v - np.abs(b))
    # Penumbra widens with the distance from the blocker to the surface.
    soft = np.float32(0.01) + np.float32(0.04) * np.abs(travel)
    shadow = np.clip(0.5 + inside / soft, 0.0, 1.0) * between
    return (1.0 - shadow).astype(np.float32)


def render_view(scene: Scene, cam: Camera, w: int, h: int, lighting: Lighting,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Render linear RGB (h, w, 3) float32 and z-depth (h, w) float32 (0 where empty)."""
    inv, ids, views = rasterise(scene.planes, cam, w, h)
    out = np.empty((h, w, 3), np.float32)
    empty = ids < 0
    if empty.any():  # nothing there: a dim, noisy backdrop rather than black holes
        out[empty] = rng.uniform(0.05, 0.3, 3).astype(np.float32)
    for pv in views:
        plane = scene.planes[pv.index]
        x0, y0, x1, y1 = pv.roi
        mask = ids[y0:y1, x0:x1] == pv.index
        if not mask.any():
            continue
        H = _texel_homography(plane, cam)
        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        H_roi = T @ H
        # Pick a pre-filtered texture level (a per-plane mipmap) so distant surfaces do not alias.
        yy, xx = np.nonzero(mask[::8, ::8])
        level = _texture_level(np.linalg.inv(H_roi), xx * 8.0, yy * 8.0) if len(xx) else 1.0
        tex = plane.texture.image
        th, tw = tex.shape[:2]
        if level > 1.25:
            nw, nh = max(2, round(tw / level)), max(2, round(th / level))
            tex = cv2.resize(tex, (nw, nh), interpolation=cv2.INTER_AREA)
            kx, ky = nw / tw, nh / th
            # Resized texel s' relates to s by (s' + 0.5) = (s + 0.5) k (pixel centres preserved).
            H_roi = H_roi @ np.array([[1.0 / kx, 0.0, 0.5 / kx - 0.5], [0.0, 1.0 / ky, 0.5 / ky - 0.5], [0.0, 0.0, 1.0]])
        warped = cv2.warpPerspective(tex, H_roi, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=plane.texture.border)
        shade = _shading(pv, cam, lighting, inv[y0:y1, x0:x1], mask)
        colour = np.asarray(warped, np.float32) * plane.tint.astype(np.float32)
        colour *= shade[..., None] if isinstance(shade, np.ndarray) else shade
        np.copyto(out[y0:y1, x0:x1], colour, where=mask[..., None])
    depth = np.where(ids >= 0, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)
    return out, depth
