"""Mapping: a COLMAP database with verified two-view geometries -> cameras and 3D points.

`map_database` runs pycolmap's incremental mapper (or its global one, GLOMAP, with
``mapper="global"``), keeps the largest model, writes it in COLMAP's binary and text formats
and summarises it. The database may come from our matches (:func:`impcli.batch.export_colmap`)
or from COLMAP's own SIFT (:mod:`.colmap_baseline`): the mapper cannot tell. This is the
library function other jobs (distributed runs, SfM labels for training) call.

pycolmap is optional (the `[colmap]` extra) and imported only here, when mapping runs.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from ..errors import ImpError
from .scoring import CameraPose

MAPPERS = ("incremental", "global")
#: Folders under the output: the model in COLMAP's binary and text formats.
MODEL_DIR, MODEL_TEXT_DIR = "model", "model-text"


def import_pycolmap() -> Any:
    """pycolmap (4.0 or newer, checked by the database writer's import), or an ImpError
    naming the extra to install."""
    from ..io.colmap import import_pycolmap as import_checked

    try:
        import pycolmap  # noqa: F401 - only to tell a missing package from an old one
    except ImportError:
        raise ImpError('reconstruction needs pycolmap: pip install -e ".[colmap]" (or pip install "impcli[colmap]")') from None
    return import_checked()


@contextlib.contextmanager
def quiet_logs(pycolmap: Any) -> Iterator[None]:
    """COLMAP logs every step at INFO to stderr; keep warnings and errors only, then restore."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 1)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


@dataclass(frozen=True)
class MapperOptions:
    """How to map: the mapper, whether intrinsics are refined, threads (-1: all), the seed,
    and the fewest verified matches for a pair to count."""

    mapper: str = "incremental"
    refine_intrinsics: bool = True
    threads: int = -1
    seed: int = 0
    min_num_matches: int = 15

    def __post_init__(self) -> None:
        if self.mapper not in MAPPERS:
            raise ImpError(f"--mapper must be one of {', '.join(MAPPERS)}, got {self.mapper!r}")


@dataclass
class MappingResult:
    """The model written (paths), what it holds, and the images left out."""

    model_dir: Path
    text_dir: Path
    images: int
    registered: int
    points: int
    mean_track_length: float
    mean_reprojection_error: float
    unregistered: list[str]
    poses: dict[str, CameraPose] = field(repr=False)
    time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": str(self.model_dir), "model_text": str(self.text_dir),
            "images": self.images, "registered": self.registered, "points": self.points,
            "mean_track_length": self.mean_track_length,
            "mean_reprojection_error_px": self.mean_reprojection_error,
            "unregistered": self.unregistered, "mapping_s": self.time_s,
        }


def _incremental_options(pycolmap: Any, options: MapperOptions) -> Any:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = options.threads
    opts.random_seed = options.seed
    opts.min_num_matches = options.min_num_matches
    opts.min_model_size = 3  # small collections are models too
    if not options.refine_intrinsics:
        opts.ba_refine_focal_length = False
        opts.ba_refine_extra_params = False
        opts.ba_refine_principal_point = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
    return opts


def _global_options(pycolmap: Any, options: MapperOptions) -> Any:
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = options.threads
    opts.random_seed = options.seed
    opts.min_num_matches = options.min_num_matches
    opts.min_model_size = 3
    if not options.refine_intrinsics:
        opts.mapper.bundle_adjustment.refine_focal_length = False
        opts.mapper.bundle_adjustment.refine_extra_params = False
        opts.mapper.bundle_adjustment.refine_principal_point = False
    return opts


def _run_mapper(pycolmap: Any, database: Path, images: Path, work: Path, options: MapperOptions) -> dict[int, Any]:
    if options.mapper == "global":
        return pycolmap.global_mapping(database, images, work, _global_options(pycolmap, options))
    return pycolmap.incremental_mapping(database, images, work, _incremental_options(pycolmap, options))


def _no_model_reason(pycolmap: Any, database: Path, min_num_matches: int) -> str:
    db = pycolmap.Database.open(str(database))
    try:
        images, verified = db.num_images(), db.num_verified_image_pairs()
        strong = sum(1 for _, geometry in zip(*db.read_two_view_geometries())
                     if len(geometry.inlier_matches) >= min_num_matches) if verified else 0
    finally:
        db.close()
    if images < 2:
        return f"the database holds {images} image(s); a reconstruction needs two or more"
    if strong == 0:
        return (f"no image pair has {min_num_matches} or more verified matches ({verified} verified pairs): "
                "the images do not overlap, or matching failed")
    return f"the mapper found no initial pair to start from among {strong} verified pairs (too little parallax or too few matches)"


def model_poses(reconstruction: Any) -> dict[str, CameraPose]:
    """World-to-camera poses of the registered images, by name."""
    poses: dict[str, CameraPose] = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        pose = image.cam_from_world()
        poses[image.name] = CameraPose(pose.rotation.matrix(), pose.translation.copy())
    return poses


def _database_image_names(pycolmap: Any, database: Path) -> list[str]:
    db = pycolmap.Database.open(str(database))
    try:
        return sorted(image.name for image in db.read_all_images())
    finally:
        db.close()


def map_database(database: str | os.PathLike[str], images: str | os.PathLike[str], out: str | os.PathLike[str],
                 options: MapperOptions = MapperOptions()) -> MappingResult:
    """Map the database, write OUT/model (binary) and OUT/model-text, and return the summary.

    The largest model wins when the mapper splits the collection. Images of the database
    that it does not hold are listed in `unregistered`. No model at all is an ImpError with
    the reason.
    """
    pycolmap = import_pycolmap()
    database, images, out = _checked_inputs(database, images, out)
    work = _fresh(out / ".mapping")  # an interrupted run's partial models go
    start = time.perf_counter()
    try:
        with quiet_logs(pycolmap):
            models = _run_mapper(pycolmap, database, images, work, options)
        elapsed = time.perf_counter() - start
        models = {index: model for index, model in (models or {}).items() if model.num_reg_images() > 0}
        if not models:
            raise ImpError(f"no reconstruction: {_no_model_reason(pycolmap, database, options.min_num_matches)}")
        best = max(models.values(), key=lambda model: (model.num_reg_images(), model.num_points3D()))
        return _written(pycolmap, best, database, out, elapsed)
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(work)


def triangulate_database(database: str | os.PathLike[str], images: str | os.PathLike[str],
                         out: str | os.PathLike[str], reference: str | os.PathLike[str],
                         options: MapperOptions = MapperOptions(), model: Any = None) -> MappingResult:
    """Known cameras: triangulate the database's matches into the poses and intrinsics of the
    COLMAP model in `reference` (hloc's triangulation), instead of mapping. Poses and intrinsics
    stay as they are; only 3D points are made, then refined.

    Every image of the reference must be in the database, at the reference camera's size (the
    same photos); the database's images are put on the reference's cameras (it is rewritten),
    and those the reference does not hold are `unregistered`. Writes and returns as
    `map_database` does. `model`: the reference already read (`read_model(reference)`), if it was.
    """
    from .cameras import cameras_from_model  # cameras.py imports this module

    pycolmap = import_pycolmap()
    database, images, out = _checked_inputs(database, images, out)
    model = read_model(reference) if model is None else model
    _check_reference(pycolmap, model, database, reference)
    cameras_from_model(database, model)
    work = _fresh(out / ".triangulation")
    opts = _incremental_options(pycolmap, options)
    start = time.perf_counter()
    try:
        try:
            with quiet_logs(pycolmap):
                triangulated = pycolmap.triangulate_points(model, database, images, work, clear_points=True,
                                                           options=opts, refine_intrinsics=False)
        except (ValueError, RuntimeError, IndexError) as exc:  # pycolmap's failed checks
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ImpError(f"triangulation into {reference} failed: {first}") from None
        elapsed = time.perf_counter() - start
        if triangulated.num_points3D() == 0:
            raise ImpError(f"no 3D point could be triangulated into {reference}: "
                           f"{_no_model_reason(pycolmap, database, options.min_num_matches)}")
        return _written(pycolmap, triangulated, database, out, elapsed)
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(work)


def _checked_inputs(database: str | os.PathLike[str], images: str | os.PathLike[str],
                    out: str | os.PathLike[str]) -> tuple[Path, Path, Path]:
    database, images, out = Path(database), Path(images), Path(out)
    if not database.is_file():
        raise ImpError(f"COLMAP database not found: {database}")
    if not images.is_dir():
        raise ImpError(f"image folder not found: {images}")
    return database, images, out


def _fresh(folder: Path) -> Path:
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    return folder


def _check_reference(pycolmap: Any, model: Any, database: Path, reference: str | os.PathLike[str]) -> None:
    """The reference must describe the database's photos: the same names, the same sizes."""
    db = pycolmap.Database.open(str(database))
    try:
        ours = {image.name: image.camera_id for image in db.read_all_images()}
        sizes = {camera.camera_id: (camera.width, camera.height) for camera in db.read_all_cameras()}
    finally:
        db.close()
    theirs = {image.name: image.camera_id for image in model.images.values()}
    missing = sorted(set(theirs) - set(ours))
    if missing:
        raise ImpError(f"the reference model {reference} holds {len(missing)} image(s) this run has no features for "
                       f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}): give it the same photos")
    for name, camera_id in theirs.items():
        camera = model.cameras[camera_id]
        if (camera.width, camera.height) != sizes[ours[name]]:
            w, h = sizes[ours[name]]
            raise ImpError(f"the reference model's camera for {name} is {camera.width} x {camera.height} pixels, "
                           f"the image {w} x {h}: the reference must be of the same photos at their size")


def _written(pycolmap: Any, model: Any, database: Path, out: Path, elapsed: float) -> MappingResult:
    """Write OUT/model and OUT/model-text and summarise the model against the database's images."""
    model_dir, text_dir = _fresh(out / MODEL_DIR), _fresh(out / MODEL_TEXT_DIR)
    model.write_binary(str(model_dir))
    model.write_text(str(text_dir))
    poses = model_poses(model)
    names = _database_image_names(pycolmap, database)
    return MappingResult(
        model_dir=model_dir, text_dir=text_dir, images=len(names), registered=len(poses),
        points=int(model.num_points3D()), mean_track_length=float(model.compute_mean_track_length()),
        mean_reprojection_error=float(model.compute_mean_reprojection_error()),
        unregistered=[name for name in names if name not in poses], poses=poses, time_s=elapsed,
    )


def is_model_folder(folder: str | os.PathLike[str]) -> bool:
    """Does `folder` hold a COLMAP model (binary or text)? Reads no file and needs no pycolmap."""
    return any((Path(folder) / f"images.{ext}").is_file() for ext in ("bin", "txt"))


#: Seconds a model may take to read in the check, plus this many per megabyte of its files:
#: pycolmap reads about 100 MB/s, so only a reader that is stuck runs past it.
_READ_CHECK_S, _READ_CHECK_S_PER_MB = 20.0, 0.5

_READ_IN_CHILD = "import sys, pycolmap; pycolmap.Reconstruction(sys.argv[1])"


def _check_model_readable(path: Path) -> None:
    """ImpError when pycolmap cannot read the model without hanging or crashing.

    pycolmap's binary reader takes the counts of a truncated file from past its end and
    loops on them forever (a points3D.bin of 0 bytes does); so the model is first read in a
    child process with a time limit, which also keeps a crash of the reader out of ours.
    """
    size_mb = sum(p.stat().st_size for p in path.iterdir() if p.is_file()) / 1e6
    limit = _READ_CHECK_S + _READ_CHECK_S_PER_MB * size_mb
    try:
        child = subprocess.run([sys.executable, "-c", _READ_IN_CHILD, str(path)], capture_output=True, timeout=limit)
    except subprocess.TimeoutExpired:
        raise ImpError(f"cannot read the model in {path}: its reader was still running after {limit:.0f} s "
                       "(a truncated or damaged file?)") from None
    if child.returncode < 0:
        raise ImpError(f"cannot read the model in {path}: its reader crashed (signal {-child.returncode}); "
                       "the files are damaged")


def read_model(model_dir: str | os.PathLike[str]) -> Any:
    """A COLMAP model folder (binary or text) as a pycolmap.Reconstruction, or one ImpError."""
    pycolmap = import_pycolmap()
    path = Path(model_dir)
    if not path.is_dir():
        raise ImpError(f"model folder not found: {model_dir}")
    _check_model_readable(path)
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
        raise ImpError(f"cannot read the model in {model_dir}: {str(exc).splitlines()[0] if str(exc) else exc}") from None


def read_model_poses(model_dir: str | os.PathLike[str]) -> dict[str, CameraPose]:
    """The registered poses of a model written by `map_database` (or by COLMAP)."""
    return model_poses(read_model(model_dir))
