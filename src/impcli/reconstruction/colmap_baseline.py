"""The baseline: COLMAP's own pipeline through pycolmap (SIFT, exhaustive matching, same mapper).

The cameras are assigned exactly as for our pipeline (:func:`.cameras.assign_cameras`),
before matching, so that COLMAP's geometric verification uses the same intrinsics (an
essential matrix where a focal length is known) and the mapper starts from the same
cameras: the rows differ in features and matching only.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

from ..io.results import write_json_atomic
from .cameras import assign_cameras, camera_priors, shares_camera
from .mapping import MapperOptions, import_pycolmap, map_database, quiet_logs
from .pairs import exhaustive_pairs, list_images
from .pipeline import DATABASE_FILE, SUMMARY_FILE, CameraOptions, ReconstructionRun

#: COLMAP's default SIFT budget per image.
COLMAP_MAX_FEATURES = 8192


def colmap_reconstruct(images: str | os.PathLike[str], out: str | os.PathLike[str], *,
                       cameras: CameraOptions = CameraOptions(), mapper: MapperOptions = MapperOptions(),
                       max_features: int = COLMAP_MAX_FEATURES) -> ReconstructionRun:
    """Reconstruct with COLMAP's SIFT and exhaustive matcher on the CPU; OUT as `reconstruct` writes it."""
    pycolmap = import_pycolmap()
    folder, out = Path(images), Path(out)
    names = list_images(folder)
    out.mkdir(parents=True, exist_ok=True)
    priors = camera_priors(folder, names, K=cameras.K, known=cameras.known, use_exif=cameras.use_exif)
    shared = shares_camera(cameras.mode, priors)
    database = out / DATABASE_FILE
    with contextlib.suppress(FileNotFoundError):
        database.unlink()  # COLMAP would add to an old database, not replace it
    times: dict[str, float] = {}

    start = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = mapper.threads
    extraction.sift.max_num_features = max_features
    with quiet_logs(pycolmap):
        pycolmap.extract_features(database, folder, image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    times["features"] = time.perf_counter() - start

    start = time.perf_counter()
    written = assign_cameras(database, priors, shared)
    times["database"] = time.perf_counter() - start

    start = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = mapper.threads
    with quiet_logs(pycolmap):
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    times["matching"] = time.perf_counter() - start

    refine = cameras.refine if cameras.refine is not None else not all(p.fixed for p in priors.values())
    result = map_database(database, folder, out, MapperOptions(**{**mapper.__dict__, "refine_intrinsics": refine}))
    times["mapping"] = result.time_s
    result.unregistered = [name for name in names if name not in result.poses]
    result.images = len(names)
    run = ReconstructionRun(result, exhaustive_pairs(names), written, {}, 0, times)
    write_json_atomic(out / SUMMARY_FILE, run.to_dict())
    return run
