"""The data types of a synthetic scene: textured planes, cameras, lighting, the rendered pair."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...geometry.epipolar import essential_from_pose, fundamental_from_essential


#: Geometry closer than this (metres) to a camera centre is clipped.
NEAR = 0.05
#: World "up" (the world y axis points down).
UP = np.array([0.0, -1.0, 0.0])


def unit(v: np.ndarray) -> np.ndarray:
    """`v` scaled to length 1."""
    return v / np.linalg.norm(v)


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
