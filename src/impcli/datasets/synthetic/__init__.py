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

Modules, in the order a pair is made: ``types`` (the data), ``textures`` (photo crops,
repeated and procedural surfaces), ``layouts`` (rooms, boxes, floating quads), ``cameras``
(two poses within a range), ``render`` (warps and z-buffer), ``photometric`` (lighting
change, camera response) and ``pairs`` (:func:`generate_pair`, which draws until the views
overlap).
"""


from .cameras import CameraRange, look_at, rotation_angle
from .layouts import SCENE_KINDS
from .pairs import generate_pair
from .photometric import camera_response
from .render import rasterise, render_view
from .textures import TextureBank, procedural_photo, procedural_texture, repeated_probability
from .types import Camera, Lighting, Occluder, Plane, Scene, SyntheticPair, Texture

__all__ = [
    "SCENE_KINDS", "Camera", "CameraRange", "Lighting", "Occluder", "Plane", "Scene", "SyntheticPair", "Texture",
    "TextureBank", "camera_response", "generate_pair", "look_at", "procedural_photo", "procedural_texture",
    "rasterise", "render_view", "repeated_probability", "rotation_angle",
]
