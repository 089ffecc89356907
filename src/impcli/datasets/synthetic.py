"""Synthetic two-view pairs of textured planar 3D scenes, with exact depth and pose.

A scene is a set of textured rectangles (room walls, boxes, free-floating quads in front
of a background plane). Two pinhole cameras look at it; each view is rendered by warping
every rectangle's texture with its plane-induced homography and resolving visibility with
a z-buffer whose depths come analytically from the plane equations. Because every pixel
is the exact image of a known 3D point, the depth maps, the relative pose and therefore
E and F are exact, which is what ground-truth matches for training need.

Conventions
-----------
* Camera frame: x right, y down, z forward. World frame: y down as well (floor at y = 0,
  things above the floor have y < 0).
* A camera maps world points by ``X_cam = R_w X_world + t_w``.
* The relative pose is T_0to1: ``X1 = R X0 + t``.
* Pixel centres sit at integer coordinates, in the images, the depth maps and in K.
* Depth maps hold z-depth (distance along the optical axis), 0 where no surface is seen.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry.epipolar import essential_from_pose, fundamental_from_essential

#: Scene kinds, drawn uniformly by :func:`generate_pair`.
SCENE_KINDS = ("room", "boxes", "floating")

_NEAR = 0.05  # metres; geometry closer than this to a camera centre is clipped
_UP = np.array([0.0, -1.0, 0.0])  # world "up" (the world y axis points down)


def default_texture_dir() -> Path:
    """``<repo>/../shared/data/textures``, the folder of photographs used as textures."""
    repo = Path(__file__).resolve().parents[3]
    return repo.parent / "shared" / "data" / "textures"


# --------------------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------------------


@dataclass
class SyntheticPair:
    """Two rendered views of one scene with exact geometry.

    image0, image1: (H, W, 3) uint8 RGB. depth0, depth1: (H, W) float32 z-depth, 0 where
    empty. K0, K1: (3, 3) intrinsics. R, t: relative pose T_0to1 (``X1 = R X0 + t``).
    """

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    R: np.ndarray
    t: np.ndarray
    seed: int = -1
    scene_kind: str = ""

    @property
    def T_0to1(self) -> np.ndarray:
        """4x4 homogeneous relative pose."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def E(self) -> np.ndarray:
        """Essential matrix, ``x1n^T E x0n = 0`` for normalised coordinates."""
        return essential_from_pose(self.R, self.t)

    @property
    def F(self) -> np.ndarray:
        """Fundamental matrix, ``x1^T F x0 = 0`` for pixel coordinates."""
        return fundamental_from_essential(self.E, self.K0, self.K1)


@dataclass
class Texture:
    """An RGB float32 image in [0, 1] and the OpenCV border mode that tiles it.

    Periodic patterns tile seamlessly with BORDER_WRAP; photographs are mirrored
    (BORDER_REFLECT_101) so that tiling shows no seams.
    """

    image: np.ndarray
    border: int


@dataclass
class Plane:
    """A textured rectangle ``centre + a * axis_u + b * axis_v`` with |a| <= half_u, |b| <= half_v.

    The texture is laid on the plane at ``density`` texels per metre from the origin
    corner ``centre - half_u * axis_u - half_v * axis_v`` shifted by ``offset`` texels;
    ``tint`` is a per-plane RGB albedo factor.
    """

    centre: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float
    texture: Texture
    density: float
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        """(4, 3) world corners in polygon order."""
        u, v = self.axis_u * self.half_u, self.axis_v * self.half_v
        return np.stack([self.centre - u - v, self.centre + u - v, self.centre + u + v, self.centre - u + v])

    def texel_to_world(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin, e_s, e_q) with ``X(s, q) = origin + s e_s + q e_q`` for texel (s, q)."""
        e_s = self.axis_u / self.density
        e_q = self.axis_v / self.density
        corner = self.centre - self.half_u * self.axis_u - self.half_v * self.axis_v
        origin = corner - self.offset[0] * e_s - self.offset[1] * e_q
        return origin, e_s, e_q


@dataclass
class Camera:
    """Pinhole camera: intrinsics K and world-to-camera pose (R_w, t_w)."""

    K: np.ndarray
    R_w: np.ndarray
    t_w: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R_w.T @ self.t_w

    def scaled(self, s: float) -> "Camera":
        """The same camera for an image resized by ``s`` (pixel centres kept at integers)."""
        S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
        return Camera(S @ self.K, self.R_w, self.t_w)


@dataclass
class Occluder:
    """An unseen rectangle between the key light and the scene; it casts a soft shadow."""

    centre: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float


@dataclass
class Lighting:
    """Ambient plus one key light (point light when ``position`` is set, else directional)."""

    ambient: float
    intensity: float
    direction: np.ndarray | None = None  # unit vector from surfaces towards the light
    position: np.ndarray | None = None
    reference_distance: float = 2.0
    occluders: list[Occluder] = field(default_factory=list)


@dataclass
class Scene:
    planes: list[Plane]
    kind: str
    lighting: Lighting
    bounds: tuple[np.ndarray, np.ndarray] | None = None  # cameras must stay inside (room-like)
    solids: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)  # (centre, R, half)
    targets: list[int] = field(default_factory=list)  # planes the cameras may look at


# --------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------


def repeated_probability(p: float) -> float:
    """``p`` as a float; ValueError unless it is a probability (``TextureBank.repeated``)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"repeated must be a probability in [0, 1], got {p}")
    return float(p)


class TextureBank:
    """Random texture crops from a folder of photographs, plus procedural surfaces.

    Decoded photographs are kept in a small LRU cache; the bank is deterministic given the
    random generator passed to each call (the file list is sorted).
    """

    def __init__(self, folder: str | Path | None = None, cache_size: int = 256, repeated: float = 0.0):
        self.repeated = repeated_probability(repeated)
        self.folder = Path(folder) if folder is not None else default_texture_dir()
        exts = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in exts) if self.folder.is_dir() else []
        if not self.files:
            raise FileNotFoundError(f"no texture images found in {self.folder}")
        self._cache: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    def _photo(self, path: Path) -> np.ndarray:
        img = self._cache.get(path)
        if img is None:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise OSError(f"cannot read texture {path}")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            self._cache[path] = img
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(path)
        return img

    def photo_crop(self, rng: np.random.Generator) -> np.ndarray:
        """A random crop (random scale and aspect) of a random photograph, float32 in [0, 1]."""
        img = self._photo(self.files[int(rng.integers(len(self.files)))])
        h, w = img.shape[:2]
        frac = rng.uniform(0.3, 1.0)
        aspect = math.exp(rng.uniform(-0.4, 0.4))
        cw = int(np.clip(frac * min(h, w) * aspect, 32, w))
        ch = int(np.clip(frac * min(h, w) / aspect, 32, h))
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw].astype(np.float32) / 255.0
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop)

    def repeated_crop(self, rng: np.random.Generator) -> np.ndarray:
        """A grid of near-copies of one small photo crop on a plain ground, float32 in [0, 1].

        Windows on a facade, prints on tiles, one product along a shelf: every copy gives
        nearly the same descriptor, so only the geometry of the scene can tell them apart.
        The grid is periodic (gaps on both sides of a cell), so it tiles with BORDER_WRAP.
        """
        ew = int(rng.integers(24, 97))
        eh = int(np.clip(ew * math.exp(rng.uniform(-0.5, 0.5)), 20, 128))
        element = cv2.resize(self.photo_crop(rng), (ew, eh), interpolation=cv2.INTER_AREA)
        cw = ew + max(2, int(ew * rng.uniform(0.15, 0.9)))
        ch = eh + max(2, int(eh * rng.uniform(0.15, 0.9)))
        nx, ny = int(rng.integers(3, 9)), int(rng.integers(2, 7))
        h, w = ch * ny, cw * nx
        img = np.broadcast_to(_random_colour(rng), (h, w, 3)).astype(np.float32)
        x0, y0 = (cw - ew) // 2, (ch - eh) // 2
        for j in range(ny):
            for i in range(nx):
                gain = 1.0 + rng.uniform(-0.05, 0.05)  # copies are alike, not pixel-identical
                dx, dy = rng.integers(-1, 2, 2)
                y, x = j * ch + y0 + int(dy), i * cw + x0 + int(dx)
                img[y : y + eh, x : x + ew] = element * gain
        img *= 1.0 + rng.uniform(0.01, 0.05) * _periodic_noise(rng, h, w, 1.5)[..., None]
        img += rng.uniform(0.003, 0.012) * _periodic_noise(rng, h, w, 0.3)[..., None]
        return np.clip(img, 0.0, 1.0)

    def sample(self, rng: np.random.Generator, p_procedural: float) -> Texture:
        """A photograph crop, or with probability ``p_procedural`` an indoor-like surface.

        With probability ``self.repeated`` (0 unless asked, which leaves the draws of older
        caches unchanged) the surface is a repeated pattern instead (:meth:`repeated_crop`).
        """
        if self.repeated > 0.0 and rng.random() < self.repeated:
            return Texture(self.repeated_crop(rng), cv2.BORDER_WRAP)
        if rng.random() >= p_procedural:
            return Texture(self.photo_crop(rng), cv2.BORDER_REFLECT_101)
        kind = rng.choice(["flat", "tiles", "bricks", "stripes", "checker", "blurred", "lowcontrast"],
                          p=[0.24, 0.14, 0.12, 0.12, 0.06, 0.18, 0.14])
        if kind == "blurred":
            crop = self.photo_crop(rng)
            sigma = rng.uniform(2.0, 8.0) * max(crop.shape[:2]) / 400.0
            return Texture(cv2.GaussianBlur(crop, (0, 0), sigma), cv2.BORDER_REFLECT_101)
        if kind == "lowcontrast":
            crop = self.photo_crop(rng)
            mean = crop.mean(axis=(0, 1), keepdims=True)
            return Texture((mean + rng.uniform(0.1, 0.35) * (crop - mean)).astype(np.float32), cv2.BORDER_REFLECT_101)
        return Texture(procedural_texture(rng, str(kind)), cv2.BORDER_WRAP)


def _periodic_noise(rng: np.random.Generator, h: int, w: int, beta: float) -> np.ndarray:
    """Zero-mean, unit-std noise with a 1/f^beta spectrum; periodic, so it tiles seamlessly."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spectrum = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f**beta
    spectrum[0, 0] = 0.0
    noise = np.fft.irfft2(spectrum, s=(h, w))
    return (noise / (noise.std() + 1e-12)).astype(np.float32)


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """A plausible surface colour: mostly desaturated, sometimes vivid."""
    grey = rng.uniform(0.15, 0.9)
    sat = rng.uniform(0.0, 0.5) if rng.random() < 0.8 else rng.uniform(0.5, 1.0)
    hue = rng.uniform(0.0, 1.0, 3)
    return np.clip(grey * (1.0 - sat + sat * 2.0 * hue / hue.sum() * 1.5), 0.02, 1.0).astype(np.float32)


def procedural_texture(rng: np.random.Generator, kind: str) -> np.ndarray:
    """A periodic indoor-like surface: flat, tiles, bricks, stripes or checker (float32 RGB)."""
    base = _random_colour(rng)
    if kind == "flat":
        h = w = 256
        img = np.broadcast_to(base, (h, w, 3)).copy()
    elif kind in ("tiles", "checker"):
        period = int(rng.integers(16, 64))
        n = int(rng.integers(3, 7))
        h = w = period * n
        y, x = np.mgrid[0:h, 0:w]
        cells = (y // period) * n + (x // period)
        if kind == "checker":
            other = _random_colour(rng)
            img = np.where((((y // period) + (x // period)) % 2 == 0)[..., None], base, other)
        else:
            jitter = 1.0 + rng.uniform(-0.06, 0.06, (n * n, 1)).astype(np.float32)
            img = base[None, :] * jitter[cells.ravel()].reshape(h, w, 1)
            grout = max(1, int(period * rng.uniform(0.04, 0.12)))
            line = ((y % period) < grout) | ((x % period) < grout)
            img = np.where(line[..., None], _random_colour(rng) * 0.8, img)
    elif kind == "bricks":
        bh = int(rng.integers(10, 32))
        bw = int(bh * rng.uniform(1.8, 3.2))
        rows, cols = int(rng.integers(4, 9)) * 2, int(rng.integers(2, 6))
        h, w = bh * rows, bw * cols
        y, x = np.mgrid[0:h, 0:w]
        row = y // bh
        xs = (x + (row % 2) * (bw // 2)) % w
        brick = row * cols + xs // bw
        jitter = 1.0 + rng.uniform(-0.12, 0.12, (rows * cols, 1)).astype(np.float32)
        img = base[None, :] * jitter[brick.ravel()].reshape(h, w, 1)
        mortar = max(1, int(bh * rng.uniform(0.08, 0.18)))
        line = ((y % bh) < mortar) | ((xs % bw) < mortar)
        img = np.where(line[..., None], np.clip(_random_colour(rng) * 0.3 + 0.5, 0, 1), img)
    elif kind == "stripes":
        period = int(rng.integers(6, 48))
        h, w = 64, period * int(rng.integers(4, 10))
        x = np.arange(w, dtype=np.float32)
        other = _random_colour(rng)
        if rng.random() < 0.5:
            wave = 0.5 + 0.5 * np.sin(2.0 * np.pi * x / period)
        else:
            wave = ((x % period) < period * rng.uniform(0.2, 0.8)).astype(np.float32)
        img = base[None, None, :] * wave[None, :, None] + other[None, None, :] * (1.0 - wave[None, :, None])
        img = np.broadcast_to(img, (h, w, 3)).copy()
    else:
        raise ValueError(f"unknown procedural texture kind {kind!r}")
    img = img.astype(np.float32)
    h, w = img.shape[:2]
    # Faint low-frequency stains and fine grain: real "textureless" walls are never exactly flat.
    img *= 1.0 + rng.uniform(0.01, 0.06) * _periodic_noise(rng, h, w, 1.5)[..., None]
    img += rng.uniform(0.003, 0.015) * _periodic_noise(rng, h, w, 0.3)[..., None]
    return np.clip(img, 0.0, 1.0)


# --------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """A rotation about a random axis by an angle uniform in [0, max_angle] radians."""
    axis = _unit(rng.standard_normal(3))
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
        self.planes.append(Plane(np.asarray(centre, float), _unit(np.asarray(axis_u, float)),
                                 _unit(np.asarray(axis_v, float)), float(half_u), float(half_v),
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
    solids, boxes = [], []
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
                            direction=_unit(np.array([rng.uniform(-1, 1), -rng.uniform(0.5, 2.0), rng.uniform(-1, 1)])))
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
                        direction=_unit(np.array([rng.uniform(-1, 1), -rng.uniform(0.2, 1.5), -rng.uniform(0.2, 1.0)])))
    _add_occluders(rng, lighting, np.array([0.0, 0.0, 0.5 * zb]), 0.3 * zb)
    return Scene(b.planes, "floating", lighting, None, [], quads + [bg])


def _light_position_in(rng: np.random.Generator, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    lo, hi = bounds
    return np.array([rng.uniform(lo[0] + 0.3, hi[0] - 0.3), lo[1] + rng.uniform(0.1, 0.5), rng.uniform(lo[2] + 0.3, hi[2] - 0.3)])


def _add_occluders(rng: np.random.Generator, lighting: Lighting, around: np.ndarray, spread: float) -> None:
    """Unseen blockers of the key light (window frames, shelves off-screen) for cast shadows."""
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        anchor = around + rng.normal(0.0, spread, 3)
        towards = lighting.direction if lighting.direction is not None else _unit(lighting.position - anchor)
        dist = rng.uniform(0.5, 3.0)
        if lighting.position is not None:
            dist = min(dist, 0.8 * float(np.linalg.norm(lighting.position - anchor)))
        rot = _random_rotation(rng, np.pi)
        lighting.occluders.append(Occluder(anchor + towards * dist, rot[:, 0], rot[:, 1],
                                           rng.uniform(0.2, 1.2), rng.uniform(0.05, 1.0)))


# --------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------


def look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R_w, t_w) for a camera at ``centre`` looking at ``target``, rolled."""
    z = _unit(target - centre)
    x = np.cross(z, _UP)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down
        x = np.array([1.0, 0.0, 0.0])
    x = _unit(x)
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
    direction = _unit(_unit(lateral) + view * rng.normal(0.0, 0.4))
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


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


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
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= _NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        pin, qin = p[2] >= _NEAR, q[2] >= _NEAR
        if pin:
            out.append(p)
        if pin != qin:
            s = (_NEAR - p[2]) / (q[2] - p[2])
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
        mask &= inv < np.float32(1.0 / _NEAR)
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
        colour = warped * plane.tint.astype(np.float32)
        colour *= shade[..., None] if np.ndim(shade) else shade
        np.copyto(out[y0:y1, x0:x1], colour, where=mask[..., None])
    depth = np.where(ids >= 0, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)
    return out, depth


# --------------------------------------------------------------------------------------
# Photometric changes
# --------------------------------------------------------------------------------------


def _perturb_lighting(rng: np.random.Generator, light: Lighting) -> Lighting:
    """The same scene under changed illumination (moved/dimmed light), half of the time."""
    if rng.random() < 0.5:
        return light
    new = Lighting(ambient=float(np.clip(light.ambient * math.exp(rng.normal(0, 0.3)), 0.15, 0.8)),
                   intensity=float(np.clip(light.intensity * math.exp(rng.normal(0, 0.4)), 0.2, 1.5)),
                   direction=None if light.direction is None else _unit(light.direction + rng.normal(0, 0.3, 3)),
                   position=None if light.position is None else light.position + rng.normal(0, 0.5, 3),
                   reference_distance=light.reference_distance,
                   occluders=light.occluders if rng.random() < 0.7 else [])
    return new


def camera_response(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Exposure, white balance, vignetting, gamma, blur, noise and JPEG: linear float -> uint8."""
    h, w = img.shape[:2]
    gain = math.exp(rng.uniform(math.log(0.55), math.log(1.7)))
    wb = (gain * np.exp(rng.normal(0.0, 0.08, 3))).astype(np.float32)
    img = img * wb
    img += rng.normal(0.0, 0.02, 3).astype(np.float32)
    if rng.random() < 0.3:
        yy, xx = np.ogrid[0:h, 0:w]
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        img *= (1.0 - rng.uniform(0.15, 0.5) * r2 / 2.0).astype(np.float32)[..., None]
    # Gamma through a lookup table: far cheaper than a per-pixel power.
    levels = 4096
    lut = (np.linspace(0.0, 1.0, levels, dtype=np.float32) ** np.float32(1.0 / rng.uniform(1.6, 2.8))).astype(np.float32)
    np.clip(img, 0.0, 1.0, out=img)
    img = lut[(img * np.float32(levels - 1) + np.float32(0.5)).astype(np.int16)]
    # Optics always blur a little (this also anti-aliases the plane edges).
    sigma = rng.uniform(0.45, 0.8)
    r = rng.random()
    if r < 0.2:
        sigma = rng.uniform(0.9, 2.0)  # defocus
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    if r > 0.9:  # motion blur
        length = int(rng.integers(3, 10))
        k = np.zeros((length, length), np.float32)
        k[length // 2, :] = 1.0 / length
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1.0)
        k = cv2.warpAffine(k, rot, (length, length))
        img = cv2.filter2D(img, -1, k / max(k.sum(), 1e-6))
    # Mostly luminance noise (demosaicing correlates the channels), and one draw per pixel is cheap.
    noise = rng.standard_normal((h, w, 1), dtype=np.float32)
    noise *= np.float32(rng.uniform(1.0, 8.0))  # in 8-bit levels
    if rng.random() < 0.4:  # shot noise: stronger in bright regions
        noise = noise * np.sqrt(np.maximum(img, 0.0))
    img *= np.float32(255.0)
    img += noise
    img += np.float32(0.5)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        quality = int(rng.integers(30, 96))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


# --------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------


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
    ``cameras`` sets the range of baselines and rotations.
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
