"""The cameras of a reconstruction: where their intrinsics come from, and how they are shared.

Each image gets a `CameraPrior`: intrinsics that are *known* (given with --K or a cameras
file: kept fixed by the mapper unless asked to refine them), a *prior* from the EXIF focal
length (refined), or nothing (COLMAP's default guess, refined). Known and EXIF intrinsics
also go to the matcher, which then estimates essential matrices and poses, not just F.

`assign_cameras` rewrites the cameras, rigs and frames of a COLMAP database written by the
batch export: one camera for all images, or one per image. Image ids, keypoints and
matches stay as they are.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..errors import ImpError
from ..geometry.pose import intrinsics_from_array
from ..io.colmap import ColmapImage, colmap_camera
from ..io.images import quiet_pillow
from ..io.text import read_text
from .mapping import import_pycolmap

#: Camera modes: `auto` shares one camera when every image has the same size and focal prior.
CAMERA_MODES = ("auto", "shared", "per-image")

# EXIF tags (PIL numbering): the Exif sub-IFD, 35 mm-equivalent focal length, focal length.
_EXIF_IFD, _FOCAL_35MM, _FOCAL = 0x8769, 0xA405, 0x920A
# The diagonal of a 36 x 24 mm frame, which FocalLengthIn35mmFilm is relative to.
_FULL_FRAME_DIAGONAL_MM = float(np.hypot(36.0, 24.0))


@dataclass(frozen=True)
class CameraPrior:
    """What is known of one image's camera: size (width, height), K (3x3, our pixel
    convention) or None, and where K came from: "known", "exif" or "default"."""

    size: tuple[int, int]
    K: np.ndarray | None
    source: str

    @property
    def fixed(self) -> bool:
        return self.source == "known"

    def key(self) -> tuple:
        """Images with equal keys can share a camera."""
        return (self.size, self.source, None if self.K is None else tuple(np.round(self.K.ravel(), 6)))


def exif_focal_pixels(path: str | os.PathLike[str]) -> float | None:
    """The focal length in pixels from the EXIF 35 mm-equivalent focal length, or None.

    The 35 mm equivalent relates the focal length to the frame diagonal (43.3 mm), so
    f_px = f35 / 43.3 * the image diagonal in pixels. Files without it (or unreadable
    EXIF) give None: the focal length is then guessed and refined.
    """
    try:
        with quiet_pillow(), Image.open(path) as image:
            exif = image.getexif()
            focal35 = exif.get_ifd(_EXIF_IFD).get(_FOCAL_35MM) or exif.get(_FOCAL_35MM)
            width, height = image.size
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return None
    try:
        focal35 = float(focal35) if focal35 is not None else 0.0
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    if not focal35 > 0:
        return None
    return focal35 / _FULL_FRAME_DIAGONAL_MM * float(np.hypot(width, height))


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) as the features see it: after the EXIF orientation is applied."""
    try:
        with quiet_pillow(), Image.open(path) as image:
            width, height = image.size
            orientation = image.getexif().get(0x0112, 1)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise ImpError(f"cannot read {path}: {exc}") from None
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)


def read_intrinsics_file(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A cameras file: `name fx fy cx cy` per line, anything after ignored (so the
    ground-truth cameras.txt of a scene reads too); '#' lines and blank lines skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for number, line in enumerate(read_text(path, "cameras file").splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 5:
            raise ImpError(f"{path} line {number}: expected 'name fx fy cx cy', got {len(fields)} fields")
        try:
            fx, fy, cx, cy = (float(v) for v in fields[1:5])
        except ValueError:
            raise ImpError(f"{path} line {number}: not a number") from None
        try:
            out[fields[0]] = intrinsics_from_array(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]))
        except ImpError as exc:
            raise ImpError(f"{path} line {number}: {exc}") from None
    return out


def camera_priors(images: str | os.PathLike[str], names: Sequence[str], K: np.ndarray | None = None,
                  known: Mapping[str, np.ndarray] | None = None, use_exif: bool = True) -> dict[str, CameraPrior]:
    """The prior of every image: `known[name]`, else `K` (for all), else EXIF, else none."""
    folder = Path(images)
    priors: dict[str, CameraPrior] = {}
    for name in names:
        size = _image_size(folder / name)
        given = (known or {}).get(name, K)
        if given is not None:
            priors[name] = CameraPrior(size, np.asarray(given, np.float64), "known")
            continue
        focal = exif_focal_pixels(folder / name) if use_exif else None
        if focal is not None:
            w, h = size
            priors[name] = CameraPrior(size, np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]]), "exif")
        else:
            priors[name] = CameraPrior(size, None, "default")
    return priors


def shares_camera(mode: str, priors: Mapping[str, CameraPrior]) -> bool:
    """Whether one camera serves all images under `mode` (see CAMERA_MODES)."""
    if mode not in CAMERA_MODES:
        raise ImpError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, got {mode!r}")
    if mode == "per-image":
        return False
    keys = {prior.key() for prior in priors.values()}
    if mode == "shared":
        sizes = {prior.size for prior in priors.values()}
        if len(sizes) > 1:
            raise ImpError(f"--camera shared needs images of one size, found {len(sizes)} sizes")
        return True
    return len(keys) <= 1


def assign_cameras(database: str | os.PathLike[str], priors: Mapping[str, CameraPrior], shared: bool) -> int:
    """Rewrite the database's cameras, rigs and frames: one camera or one per image.

    Each image keeps its id (and so its keypoints and matches); its camera is updated from
    the prior, and with `shared` every image moves to the first image's camera, the others
    being deleted. Returns the number of cameras left. An image without a prior is an error.
    """
    pycolmap = import_pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        images = sorted(db.read_all_images(), key=lambda image: image.image_id)
    finally:
        db.close()
    missing = [image.name for image in images if image.name not in priors]
    if missing:
        raise ImpError(f"no camera prior for {missing[0]}")
    cameras = {}
    for image in images:
        prior = priors[image.name]
        camera = colmap_camera(pycolmap, ColmapImage(image.name, prior.size, np.zeros((0, 2)), prior.K))
        camera.has_prior_focal_length = prior.K is not None
        camera.camera_id = images[0].camera_id if shared else image.camera_id
        cameras[image.name] = camera
    return _rewrite_cameras(pycolmap, Path(database), cameras)


def cameras_from_model(database: str | os.PathLike[str], model: Any) -> int:
    """Give each database image the camera, rig and frame ids (and the camera's model and
    parameters) that the pycolmap Reconstruction `model` holds for the image of the same name,
    as triangulation into known cameras needs. Images the model does not hold keep their
    cameras' parameters under ids the model does not use. Returns the cameras left."""
    pycolmap = import_pycolmap()
    if any(rig.num_sensors() > 1 for rig in model.rigs.values()):
        raise ImpError("reference models with multi-camera rigs are not supported")
    known = {image.name: image for image in model.images.values()}
    db = pycolmap.Database.open(str(database))
    try:
        images = sorted(db.read_all_images(), key=lambda image: image.image_id)
        own = {image.camera_id: db.read_camera(image.camera_id) for image in images if image.name not in known}
    finally:
        db.close()
    free = max([*model.cameras.keys(), *own.keys(), 0]) + 1
    for number, camera in enumerate(own.values()):
        camera.camera_id = free + number
    cameras = {image.name: model.cameras[known[image.name].camera_id] if image.name in known else own[image.camera_id]
               for image in images}
    rigs = {rig.ref_sensor_id.id: rig_id for rig_id, rig in model.rigs.items()}
    frames = {name: image.frame_id for name, image in known.items()}
    return _rewrite_cameras(pycolmap, Path(database), cameras, rigs, frames)


def _rewrite_cameras(pycolmap: Any, database: Path, cameras: Mapping[str, Any],
                     rig_ids: Mapping[int, int] | None = None, frame_ids: Mapping[str, int] | None = None) -> int:
    """Put each image (by name) on the given camera (its camera_id kept), with one rig per
    camera and one frame per image; cameras no image uses are deleted. rig_ids (camera id ->
    rig id) and frame_ids (image name -> frame id) fix those ids where given."""
    rig_ids, frame_ids = rig_ids or {}, frame_ids or {}
    db = pycolmap.Database.open(str(database))
    try:
        # Images with fixed ids first, so that new ids are drawn above theirs.
        images = sorted(db.read_all_images(), key=lambda image: (image.name not in frame_ids, image.image_id))
        db.clear_frames()  # frames point at rigs, rigs at cameras: rebuilt below
        db.clear_rigs()
        rig_of: dict[int, int] = {}  # camera id -> rig id
        for image in images:
            camera = cameras[image.name]
            if camera.camera_id not in rig_of:
                if db.exists_camera(camera.camera_id):
                    db.update_camera(camera)
                else:
                    db.write_camera(camera, use_camera_id=True)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(camera.sensor_id)
                if camera.camera_id in rig_ids:
                    rig.rig_id = rig_ids[camera.camera_id]
                rig_of[camera.camera_id] = db.write_rig(rig, use_rig_id=camera.camera_id in rig_ids)
            image.camera_id = camera.camera_id
            frame = pycolmap.Frame()
            frame.rig_id = rig_of[camera.camera_id]
            frame.add_data_id(image.data_id)  # the data id names the camera: set it first
            if image.name in frame_ids:
                frame.frame_id = frame_ids[image.name]
            image.frame_id = db.write_frame(frame, use_frame_id=image.name in frame_ids)
            db.update_image(image)
    finally:
        db.close()
    _delete_unused_cameras(database)
    return len(rig_of)


def _delete_unused_cameras(database: Path) -> None:
    """Drop the cameras no image uses (pycolmap's Database has no call for it)."""
    with contextlib.closing(sqlite3.connect(database)) as connection, connection:
        connection.execute("DELETE FROM cameras WHERE camera_id NOT IN (SELECT camera_id FROM images)")
