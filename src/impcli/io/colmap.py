"""Export to a COLMAP database (cameras, images, keypoints, matches, two-view geometries).

Written with pycolmap (optional dependency, `pip install 'impcli[colmap]'`), so that the
database has exactly the schema of the COLMAP the user runs next: the schema changed with
rigs and frames in COLMAP 3.12 and descriptor types in 4.0, and pycolmap also takes care of
pair ids and of swapping pairs into COLMAP's order.

Conventions differ from ours in one place: COLMAP puts the top-left pixel's centre at
(0.5, 0.5), we at (0, 0). Keypoints and principal points get +0.5, F is conjugated to match.
Descriptors are not written (as in hloc): COLMAP only needs them for its own matching.
The database is built in a temporary file and renamed over `path` at the end.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from ..errors import ImpError

if TYPE_CHECKING:
    import pycolmap

#: Our pixel centres are at integers, COLMAP's at half-integers.
COLMAP_OFFSET = 0.5


@dataclass
class ColmapImage:
    """An image: name relative to the image folder, size (width, height), keypoints (N, 2)
    in our pixel convention, and K (3x3) when known."""

    name: str
    size: tuple[int, int]
    keypoints: np.ndarray
    K: np.ndarray | None = None


@dataclass
class ColmapPair:
    """Matches (M, 2) between two images by name, the inlier mask and the geometry found."""

    name0: str
    name1: str
    matches: np.ndarray
    inliers: np.ndarray
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None


#: The first pycolmap with `Database.open` and the rig / frame API used here.
MIN_PYCOLMAP = (4, 0)


def import_pycolmap() -> Any:
    """pycolmap (4.0 or newer), or an ImpError that says how to install it."""
    try:
        import pycolmap
    except ImportError:
        raise ImpError("--colmap needs pycolmap: pip install 'impcli[colmap]'") from None
    version = getattr(pycolmap, "__version__", "0")
    try:
        major_minor = tuple(int(part) for part in version.split(".")[:2])
    except ValueError:
        major_minor = MIN_PYCOLMAP  # a development build: assume it is recent
    if major_minor < MIN_PYCOLMAP:
        raise ImpError(f"--colmap needs pycolmap >= 4.0, found {version}: pip install -U 'impcli[colmap]'")
    return pycolmap


def colmap_camera(pycolmap: Any, image: ColmapImage) -> "pycolmap.Camera":
    """The COLMAP camera of an image: PINHOLE from a known K, else COLMAP's default guess."""
    width, height = image.size
    if image.K is not None:
        K = image.K
        params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET]
        camera = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=params)
        camera.has_prior_focal_length = True
        return camera
    # COLMAP's own default for unknown cameras: SIMPLE_RADIAL, focal 1.2 * max side, centre pp.
    params = [1.2 * max(width, height), width / 2.0, height / 2.0, 0.0]
    return pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height, params=params)


def _colmap_F(F: np.ndarray) -> np.ndarray:
    """F for COLMAP pixel coordinates: x = x_colmap - 0.5, so F_colmap = T^T F T."""
    T = np.array([[1.0, 0.0, -COLMAP_OFFSET], [0.0, 1.0, -COLMAP_OFFSET], [0.0, 0.0, 1.0]])
    return T.T @ np.asarray(F, np.float64) @ T


def _two_view_geometry(pycolmap: Any, pair: ColmapPair) -> "pycolmap.TwoViewGeometry":
    config = pycolmap.TwoViewGeometryConfiguration
    inliers = np.asarray(pair.matches, np.uint32).reshape(-1, 2)[np.asarray(pair.inliers, bool)]
    if pair.F is None:
        return pycolmap.TwoViewGeometry(config=config.DEGENERATE)
    geometry = pycolmap.TwoViewGeometry(config=config.UNCALIBRATED, inlier_matches=inliers, F=_colmap_F(pair.F))
    if pair.E is not None and pair.R is not None and pair.t is not None:
        geometry.config = config.CALIBRATED
        geometry.E = np.asarray(pair.E, np.float64)
        rotation = pycolmap.Rotation3d(np.asarray(pair.R, np.float64))
        geometry.cam2_from_cam1 = pycolmap.Rigid3d(rotation, np.asarray(pair.t, np.float64).reshape(3))
    return geometry


def write_colmap_database(
    path: str | os.PathLike[str], images: Iterable[ColmapImage], pairs: Iterable[ColmapPair]
) -> tuple[int, int]:
    """Write a new COLMAP database at `path` (replacing one there); returns (images, pairs).

    Each image gets its own camera and a trivial rig and frame. A pair whose images are not
    both in `images`, or that repeats an image pair already written (either order), is left out.
    """
    pycolmap = import_pycolmap()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    ids: dict[str, int] = {}
    written: set[frozenset[int]] = set()
    try:
        db = pycolmap.Database.open(str(tmp))
        try:
            for image in images:
                ids[image.name] = _write_image(pycolmap, db, image)
            for pair in pairs:
                id0, id1 = ids.get(pair.name0), ids.get(pair.name1)
                if id0 is None or id1 is None or id0 == id1 or frozenset((id0, id1)) in written:
                    continue
                written.add(frozenset((id0, id1)))
                db.write_matches(id0, id1, np.asarray(pair.matches, np.uint32).reshape(-1, 2))
                db.write_two_view_geometry(id0, id1, _two_view_geometry(pycolmap, pair))
        finally:
            db.close()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return len(ids), len(written)


def _write_image(pycolmap: Any, db: Any, image: ColmapImage) -> int:
    camera = colmap_camera(pycolmap, image)
    camera.camera_id = db.write_camera(camera)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(camera.sensor_id)
    rig_id = db.write_rig(rig)
    entry = pycolmap.Image(name=image.name, camera_id=camera.camera_id)
    entry.image_id = db.write_image(entry)
    frame = pycolmap.Frame()
    frame.rig_id = rig_id
    frame.add_data_id(entry.data_id)
    db.write_frame(frame)
    keypoints = np.asarray(image.keypoints, np.float32).reshape(-1, 2) + np.float32(COLMAP_OFFSET)
    db.write_keypoints(entry.image_id, keypoints)
    return int(entry.image_id)
