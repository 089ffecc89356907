"""Scene layouts: rooms, boxes on a floor, and free-floating quads, each a list of textured planes."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .textures import TextureBank
from .types import Lighting, Occluder, Plane, Scene, Texture, unit


#: Scene kinds, drawn uniformly by :func:`generate_pair`.
SCENE_KINDS = ("room", "boxes", "floating")


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """A rotation about a random axis by an angle uniform in [0, max_angle] radians."""
    axis = unit(rng.standard_normal(3))
    rvec = axis * rng.uniform(0.0, max_angle)
    return cv2.Rodrigues(rvec)[0]


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class _SceneBuilder:
    """Adds textured planes to a scene with a texel density suited to the viewing distance."""

    def __init__(self, rng: np.random.Generator, bank: TextureBank, focal_hint: float):
        self.rng = rng
        self.bank = bank
        self.focal_hint = focal_hint
        self.planes: list[Plane] = []

    def add(self, centre, axis_u, axis_v, half_u, half_v, view_distance: float, p_procedural: float,
            texture: Texture | None = None) -> int:
        rng = self.rng
        tex = texture if texture is not None else self.bank.sample(rng, p_procedural)
        if rng.random() < 0.5:  # in-plane rotation of the texture by swapping/flipping axes
            axis_u, axis_v, half_u, half_v = axis_v, -np.asarray(axis_u), half_v, half_u
        # Texel size on screen at the typical viewing distance: log-uniform around one pixel,
        # so some surfaces are crisp, some aliased-then-blurred, some magnified and soft.
        texel_px = math.exp(rng.uniform(math.log(0.35), math.log(3.0)))
        density = self.focal_hint / (max(view_distance, 0.3) * texel_px)
        th, tw = tex.image.shape[:2]
        if tex.border != cv2.BORDER_WRAP and rng.random() < 0.6:
            # Photographs mirrored many times over a wall look like a kaleidoscope: mostly
            # stretch the crop over the plane instead (soft, magnified texture is realistic too).
            density = min(density, rng.uniform(0.5, 1.0) * min(tw / (2 * half_u), th / (2 * half_v)))
        offset = rng.uniform(0.0, 1.0, 2) * np.array([tw, th])
        tint = np.clip(1.0 + rng.normal(0.0, 0.08, 3), 0.7, 1.3)
        self.planes.append(Plane(np.asarray(centre, float), unit(np.asarray(axis_u, float)),
                                 unit(np.asarray(axis_v, float)), float(half_u), float(half_v),
                                 tex, float(density), offset, tint))
        return len(self.planes) - 1

    def add_box(self, centre: np.ndarray, rot: np.ndarray, half: np.ndarray, view_distance: float,
                p_procedural: float, bottom: bool = False) -> list[int]:
        """The faces of an oriented box (all but the bottom face unless asked)."""
        ids = []
        shared = self.bank.sample(self.rng, p_procedural) if self.rng.random() < 0.6 else None
        ax = [rot[:, 0], rot[:, 1], rot[:, 2]]
        for k in range(3):
            i, j = [m for m in range(3) if m != k]
            for sign in (-1.0, 1.0):
                if k == 1 and sign > 0 and not bottom:  # +y is down: the face on the floor
                    continue
                c = centre + sign * half[k] * ax[k]
                ids.append(self.add(c, ax[i], ax[j], half[i], half[j], view_distance, p_procedural, shared))
        return ids


def _enclosure(b: _SceneBuilder, width: float, depth: float, height: float, z0: float,
               view_distance: float, p_procedural: float) -> tuple[list[int], tuple[np.ndarray, np.ndarray]]:
    """Floor, ceiling and four walls of an axis-aligned room x in +-width/2, z in [z0, z0+depth]."""
    zc = z0 + depth / 2
    ex, ey, ez = np.eye(3)
    ids = [
        b.add([0, 0, zc], ex, ez, width / 2, depth / 2, view_distance, p_procedural),  # floor
        b.add([0, -height, zc], ex, ez, width / 2, depth / 2, view_distance, p_procedural),  # ceiling
        b.add([-width / 2, -height / 2, zc], ez, ey, depth / 2, height / 2, view_distance, p_procedural),
        b.add([width / 2, -height / 2, zc], ez, ey, depth / 2, height / 2, view_distance, p_procedural),
        b.add([0, -height / 2, z0], ex, ey, width / 2, height / 2, view_distance, p_procedural),
        b.add([0, -height / 2, z0 + depth], ex, ey, width / 2, height / 2, view_distance, p_procedural),
    ]
    bounds = (np.array([-width / 2, -height, z0]), np.array([width / 2, 0.0, z0 + depth]))
    return ids, bounds


def _wall_decorations(b: _SceneBuilder, rng: np.random.Generator, wall_ids: list[int], count: int,
                      room_centre: np.ndarray, view_distance: float) -> list[int]:
    """Posters, frames and doors hung a few millimetres in front of walls."""
    ids = []
    for _ in range(count):
        wall = b.planes[wall_ids[int(rng.integers(len(wall_ids)))]]
        hu = min(rng.uniform(0.15, 0.8), 0.45 * wall.half_u)
        hv = min(rng.uniform(0.15, 0.8), 0.45 * wall.half_v)
        a = rng.uniform(-wall.half_u + hu, wall.half_u - hu)
        c = rng.uniform(-wall.half_v + hv, wall.half_v - hv)
        n = wall.normal
        inward = n if np.dot(n, room_centre - wall.centre) > 0 else -n
        centre = wall.centre + a * wall.axis_u + c * wall.axis_v + inward * rng.uniform(0.005, 0.04)
        ids.append(b.add(centre, wall.axis_u, wall.axis_v, hu, hv, view_distance, 0.25))
    return ids


def _room_scene(rng: np.random.Generator, bank: TextureBank, focal_hint: float) -> Scene:
    """Inside a room: walls, floor, ceiling, posters and some furniture-like boxes."""
    width, depth, height = rng.uniform(3.0, 7.0), rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.2)
    b = _SceneBuilder(rng, bank, focal_hint)
    view = 0.5 * min(width, depth)
    room, bounds = _enclosure(b, width, depth, height, 0.0, view, p_procedural=0.75)
    deco = _wall_decorations(b, rng, room[2:], int(rng.integers(0, 6)), (bounds[0] + bounds[1]) / 2, view)
    solids, furniture = [], []
    for _ in range(int(rng.integers(0, 4))):
        half = np.array([rng.uniform(0.2, 0.9), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6)])
        rot = _yaw(rng.uniform(-np.pi, np.pi)) if rng.random() < 0.5 else np.eye(3)
        centre = np.array([rng.uniform(-width / 2 + 0.6, width / 2 - 0.6), -half[1],
                           rng.uniform(0.6, depth - 0.6)])
        furniture += b.add_box(centre, rot, half, view, p_procedural=0.5)
        solids.append((centre, rot, half))
    pos = _light_position_in(rng, bounds)
    lighting = Lighting(ambient=rng.uniform(0.25, 0.6), intensity=rng.uniform(0.5, 1.2), position=pos,
                        reference_distance=0.5 * (width + depth) / 2)
    targets = room[:1] + room[2:] + deco + furniture
    return Scene(b.planes, "room", lighting, bounds, solids, targets)


def _boxes_scene(rng: np.random.Generator, bank: TextureBank, focal_hint: float) -> Scene:
    """A few boxes (some stacked) on a floor, inside a large hall that fills the background."""
    b = _SceneBuilder(rng, bank, focal_hint)
    solids: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    boxes: list[int] = []
    for _ in range(int(rng.integers(1, 5))):
        half = rng.uniform(0.15, 0.75, 3)
        rot = _yaw(rng.uniform(-np.pi, np.pi))
        if solids and rng.random() < 0.3:  # stack on a previous box
            c0, _, h0 = solids[int(rng.integers(len(solids)))]
            centre = np.array([c0[0] + rng.uniform(-0.2, 0.2), c0[1] - h0[1] - half[1], c0[2] + rng.uniform(-0.2, 0.2)])
        else:
            centre = np.array([rng.uniform(-1.5, 1.5), -half[1], rng.uniform(-1.5, 1.5)])
        boxes += b.add_box(centre, rot, half, 3.0, p_procedural=0.35)
        solids.append((centre, rot, half))
    width, depth, height = rng.uniform(10.0, 24.0), rng.uniform(10.0, 24.0), rng.uniform(3.5, 8.0)
    hall, bounds = _enclosure(b, width, depth, height, -depth / 2, 6.0, p_procedural=0.55)
    if rng.random() < 0.5:
        lighting = Lighting(ambient=rng.uniform(0.3, 0.6), intensity=rng.uniform(0.5, 1.0),
                            direction=unit(np.array([rng.uniform(-1, 1), -rng.uniform(0.5, 2.0), rng.uniform(-1, 1)])))
    else:
        lighting = Lighting(ambient=rng.uniform(0.25, 0.55), intensity=rng.uniform(0.6, 1.2),
                            position=np.array([rng.uniform(-3, 3), -height + 0.3, rng.uniform(-3, 3)]),
                            reference_distance=3.0)
    _add_occluders(rng, lighting, np.zeros(3), 2.0)
    return Scene(b.planes, "boxes", lighting, bounds, solids, boxes + [hall[0]])


def _floating_scene(rng: np.random.Generator, bank: TextureBank, focal_hint: float) -> Scene:
    """6-8 rectangles at several depths in front of a background plane (and maybe a floor)."""
    b = _SceneBuilder(rng, bank, focal_hint)
    zb = rng.uniform(6.0, 14.0)
    tilt = _random_rotation(rng, np.radians(25))
    bg = b.add(np.array([0.0, 0.0, zb]), tilt[:, 0], tilt[:, 1], 3.0 * zb, 3.0 * zb, zb, p_procedural=0.4)
    quads = []
    fov = 0.45  # tan of the half field of view quads are spread over
    for _ in range(int(rng.integers(6, 9))):
        z = math.exp(rng.uniform(math.log(1.5), math.log(zb - 1.0)))
        centre = np.array([rng.uniform(-fov, fov) * z, rng.uniform(-fov, fov) * z * 0.8, z])
        rot = _random_rotation(rng, np.radians(60))
        half = z * rng.uniform(0.06, 0.28, 2)
        quads.append(b.add(centre, rot[:, 0], rot[:, 1], half[0], half[1], z, p_procedural=0.25))
    if rng.random() < 0.5:
        y = rng.uniform(1.0, 3.0)
        b.add(np.array([0.0, y, zb / 2]), np.eye(3)[0], np.eye(3)[2], 3 * zb, zb, zb / 2, p_procedural=0.5)
    lighting = Lighting(ambient=rng.uniform(0.3, 0.65), intensity=rng.uniform(0.4, 1.0),
                        direction=unit(np.array([rng.uniform(-1, 1), -rng.uniform(0.2, 1.5), -rng.uniform(0.2, 1.0)])))
    _add_occluders(rng, lighting, np.array([0.0, 0.0, 0.5 * zb]), 0.3 * zb)
    return Scene(b.planes, "floating", lighting, None, [], quads + [bg])


def _light_position_in(rng: np.random.Generator, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    lo, hi = bounds
    return np.array([rng.uniform(lo[0] + 0.3, hi[0] - 0.3), lo[1] + rng.uniform(0.1, 0.5), rng.uniform(lo[2] + 0.3, hi[2] - 0.3)])


def _add_occluders(rng: np.random.Generator, lighting: Lighting, around: np.ndarray, spread: float) -> None:
    """Unseen blockers of the key light (window frames, shelves off-screen) for cast shadows."""
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        anchor = around + rng.normal(0.0, spread, 3)
        towards = lighting.direction if lighting.direction is not None else unit(lighting.position - anchor)
        dist = rng.uniform(0.5, 3.0)
        if lighting.position is not None:
            dist = min(dist, 0.8 * float(np.linalg.norm(lighting.position - anchor)))
        rot = _random_rotation(rng, np.pi)
        lighting.occluders.append(Occluder(anchor + towards * dist, rot[:, 0], rot[:, 1],
                                           rng.uniform(0.2, 1.2), rng.uniform(0.05, 1.0)))
