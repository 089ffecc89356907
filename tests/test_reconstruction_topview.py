"""The top view of a reconstruction: cameras and points land where a floor plan puts them."""

from __future__ import annotations

import numpy as np

from impcli.reconstruction.scoring import CameraPose
from impcli.reconstruction.topview import top_view
from impcli.visualization.plot import BACKGROUND, MUTED, OUTLIER

# Two upright cameras with R = I (COLMAP's axes: x right, y down, z forward, so world up is -Y)
# at x = -1 and x = +1, looking along +Z at a wall of points at Z = 5.
R = np.eye(3)
POSES = {"a": CameraPose(R, -R @ np.array([-1.0, 0.0, 0.0])), "b": CameraPose(R, -R @ np.array([1.0, 0.0, 0.0]))}
WALL = np.array([[x, y, 5.0] for x in np.linspace(-2, 2, 41) for y in (-0.5, 0.0, 0.5)])


def _where(image: np.ndarray, colour) -> np.ndarray:
    return np.argwhere(np.all(image == np.array(colour, np.uint8), axis=-1))


def test_cameras_below_the_wall_they_face():
    image = top_view(WALL, POSES, size=400)
    cameras, points = _where(image, OUTLIER), _where(image, MUTED)
    assert len(cameras) and len(points)
    # Forward (+Z) is up the page: the wall's rows lie above the cameras' rows.
    assert points[:, 0].max() < cameras[:, 0].min()
    # Camera a (x = -1) is left of camera b: two red blobs either side of the middle column.
    assert cameras[:, 1].min() < 200 < cameras[:, 1].max()


def test_nothing_registered_is_an_empty_picture():
    image = top_view(np.zeros((0, 3)), {}, size=50)
    assert image.shape == (50, 50, 3) and (image == np.array(BACKGROUND, np.uint8)).all()
