"""`reconstruct`: a folder of photos -> COLMAP model, through the batch engine and pycolmap.

Stages, each timed and reported to a `Progress` (the batch engine's protocol):

1. features of every image (batch engine: cached in OUT/features.h5, resumable);
2. pairs (exhaustive, sequential, retrieval on the cached features, or a file) -> OUT/pairs.txt;
3. matching with IMP / EIMP and two-view geometry (OUT/matches.h5, resumable);
4. the COLMAP database OUT/database.db (batch export) with the cameras assigned here;
5. mapping (:func:`.mapping.map_database`) -> OUT/model, OUT/model-text; or, given a reference
   model of the same photos, triangulation into its known cameras (:func:`.mapping.triangulate_database`);

and OUT/summary.json, OUT/topview.png (cameras and points from above, :mod:`.topview`). A rerun after an interrupt skips the images and pairs already done;
the database and the model are rebuilt (seconds, against minutes of matching).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ImpError
from ..batch import (FEATURES_FILE, MATCHES_FILE, BatchCounts, FeatureStore, MatchStore, NoProgress, Progress,
                     export_colmap, extract, match)
from ..batch.runner import MatcherLike, as_matcher
from ..io.pairs import PairEntry
from ..io.results import write_json_atomic
from ..pipeline.options import RECONSTRUCTION_DEFAULTS
from .cameras import CameraPrior, assign_cameras, camera_priors, shares_camera
from .mapping import MapperOptions, MappingResult, import_pycolmap, map_database, read_model, triangulate_database
from .pairs import Pair, PairsSpec, list_images, make_pairs, parse_pairs_spec
from .topview import write_top_view

if TYPE_CHECKING:
    from ..pipeline.matcher import Matcher

DATABASE_FILE, PAIRS_FILE, SUMMARY_FILE, TOP_VIEW_FILE = "database.db", "pairs.txt", "summary.json", "topview.png"


@dataclass(frozen=True)
class CameraOptions:
    """Where intrinsics come from (see :mod:`.cameras`) and how cameras are shared.

    `refine` None: refine intrinsics unless every image's are known.
    """

    mode: str = "auto"
    K: np.ndarray | None = None
    known: Mapping[str, np.ndarray] | None = None
    use_exif: bool = True
    refine: bool | None = None


@dataclass
class ReconstructionRun:
    """What `reconstruct` did: the model, the pairs, the failures, the time of each stage."""

    mapping: MappingResult
    pairs: list[Pair]
    cameras: int
    failed_images: dict[str, str]
    failed_pairs: int
    stage_s: dict[str, float] = field(default_factory=dict)
    reference: str | None = None  # the model whose cameras were kept, if any

    @property
    def total_s(self) -> float:
        return float(sum(self.stage_s.values()))

    def to_dict(self) -> dict[str, Any]:
        data = self.mapping.to_dict()
        data.update({"pairs": len(self.pairs), "cameras": self.cameras, "failed_images": self.failed_images,
                     "failed_pairs": self.failed_pairs, "time_s": {**self.stage_s, "total": self.total_s}})
        if self.reference is not None:
            data["reference"] = self.reference
        return data


class _Clock:
    """Times stages into a dict."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    def stage(self, name: str, start: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start


def _entries(pairs: list[Pair], priors: Mapping[str, CameraPrior]) -> list[PairEntry]:
    """Pairs for the batch engine, with K where it is known or from EXIF (so E and R, t are
    estimated); both or neither, as the matcher needs."""
    entries = []
    for number, (name0, name1) in enumerate(pairs, start=1):
        K0, K1 = priors[name0].K, priors[name1].K
        if K0 is None or K1 is None:
            K0 = K1 = None
        entries.append(PairEntry(name0, name1, number, K0, K1))
    return entries


def reconstruction_matcher(matcher: MatcherLike) -> "Matcher":
    """The matcher of a reconstruction: a Matcher or MatcherOptions as given; keyword arguments
    (or None) on top of `RECONSTRUCTION_DEFAULTS` (no pose-guided matching unless asked for)."""
    if matcher is None or isinstance(matcher, Mapping):
        return as_matcher({**RECONSTRUCTION_DEFAULTS, **(matcher or {})})
    return as_matcher(matcher)


def _same_K(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.allclose(a, b))


def check_cached_intrinsics(matches: Path, entries: list[PairEntry]) -> None:
    """Refuse a matches.h5 whose finished pairs were matched with other intrinsics: the batch
    engine would skip them, and their E, R, t would belong to other cameras."""
    if not matches.is_file():
        return
    store = MatchStore.open(matches)
    for entry in entries:
        if store.is_complete(entry.name0, entry.name1):
            stored = store.read(entry.name0, entry.name1)
            if not (_same_K(stored["K0"], entry.K0) and _same_K(stored["K1"], entry.K1)):
                raise ImpError(f"{matches} holds matches made with other intrinsics ({entry.name0} {entry.name1}); "
                               "use another output folder or delete the file")


def _write_pairs(path: Path, pairs: list[Pair]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    os.replace(tmp, path)


def _one_step(progress: Progress, stage: str, note: str) -> None:
    progress.start(stage, 1)
    progress.update(note)


def _done(progress: Progress) -> None:
    progress.advance()
    progress.update("")


def reconstruct(images: str | os.PathLike[str], out: str | os.PathLike[str], matcher: MatcherLike = None, *,
                pairs: str | PairsSpec = "exhaustive", cameras: CameraOptions = CameraOptions(),
                mapper: MapperOptions = MapperOptions(), progress: Progress | None = None,
                engine: Any = None, reference: str | os.PathLike[str] | None = None) -> ReconstructionRun:
    """Reconstruct the images under `images` into OUT; see the module docstring for the stages.

    `matcher` is a Matcher, MatcherOptions or keyword arguments for one (IMP or EIMP); keyword
    arguments start from `RECONSTRUCTION_DEFAULTS` (see :func:`reconstruction_matcher`).
    Images that fail to load or register are listed, not fatal; no model is an ImpError.
    `engine` runs stages 1 and 3: anything with the batch engine's `extract` and `match`
    (such as :class:`impcli.cluster.ClusterEngine`); None runs them in this process.
    `reference`: a COLMAP model of these photos whose cameras are kept (poses and intrinsics):
    points are triangulated into it instead of mapping, and `cameras` is not used.
    """
    import_pycolmap()  # before any matching: the last stage needs it
    # Read once; a bad reference fails now, not after the matching.
    reference_model = None if reference is None else read_model(reference)
    progress = progress or NoProgress()
    spec = parse_pairs_spec(pairs) if isinstance(pairs, str) else pairs
    folder, out = Path(images), Path(out)
    names = list_images(folder)
    out.mkdir(parents=True, exist_ok=True)
    clock = _Clock()
    matcher = reconstruction_matcher(matcher)
    counts = BatchCounts()

    start = time.perf_counter()
    run_extract, run_match = (extract, match) if engine is None else (engine.extract, engine.match)
    features = run_extract(folder, names, out, matcher, progress=progress, counts=counts)
    clock.stage("features", start)
    usable = [name for name in names if name not in counts.bad_images]
    if len(usable) < 2:
        raise ImpError(f"no reconstruction: {len(usable)} of {len(names)} images could be read "
                       f"({'; '.join(f'{n}: {r}' for n, r in list(counts.bad_images.items())[:3])})")
    # Priors read the files' headers: only images that loaded, so a corrupt one stays a listed failure.
    priors = camera_priors(folder, usable, K=cameras.K, known=cameras.known, use_exif=cameras.use_exif)
    shared = shares_camera(cameras.mode, priors)

    start = time.perf_counter()
    _one_step(progress, "pairs", str(spec))
    descriptors = None
    if spec.needs_features:
        store = FeatureStore.open(features)
        descriptors = {name: store.read(name).descriptors for name in usable}
    chosen = make_pairs(spec, usable, descriptors)
    if not chosen:
        raise ImpError(f"no pairs to match among {len(usable)} usable images ({spec})")
    _write_pairs(out / PAIRS_FILE, chosen)
    _done(progress)
    clock.stage("pairs", start)

    start = time.perf_counter()
    entries = _entries(chosen, priors)
    check_cached_intrinsics(out / MATCHES_FILE, entries)
    matches = run_match(entries, features, out, matcher, images=folder, progress=progress, counts=counts)
    clock.stage("matching", start)

    start = time.perf_counter()
    _one_step(progress, "database", DATABASE_FILE)
    database = out / DATABASE_FILE
    export_colmap(database, entries, features, matches)
    # With a reference, triangulation puts the images on its cameras instead (cameras_from_model).
    written = assign_cameras(database, priors, shared) if reference_model is None else len(reference_model.cameras)
    _done(progress)
    clock.stage("database", start)

    refine = cameras.refine if cameras.refine is not None else not all(p.fixed for p in priors.values())
    if reference is None:
        _one_step(progress, "mapping", mapper.mapper)
        result = map_database(database, folder, out, MapperOptions(**{**mapper.__dict__, "refine_intrinsics": refine}))
    else:
        _one_step(progress, "mapping", f"triangulation into {reference}")
        result = triangulate_database(database, folder, out, reference, mapper, model=reference_model)
    _done(progress)
    clock.times["mapping"] = result.time_s
    # Images the export left out (every pair failed) are unregistered too.
    result.unregistered = [name for name in names if name not in result.poses]
    result.images = len(names)

    write_top_view(result.model_dir, out / TOP_VIEW_FILE)
    run = ReconstructionRun(result, chosen, written, dict(counts.bad_images), counts.failed, clock.times,
                            None if reference is None else str(reference))
    write_json_atomic(out / SUMMARY_FILE, run.to_dict())
    return run


def verified_inliers(matches: str | os.PathLike[str]) -> dict[Pair, int]:
    """The inlier count of every complete pair of a matches.h5 (for retrieval recall)."""
    store = MatchStore.open(matches)
    return {(a, b): int(np.count_nonzero(store.read(a, b)["inliers"])) for a, b in store.pairs()}


__all__ = ["CameraOptions", "DATABASE_FILE", "FEATURES_FILE", "MATCHES_FILE", "PAIRS_FILE", "SUMMARY_FILE", "TOP_VIEW_FILE",
           "ReconstructionRun", "reconstruct", "reconstruction_matcher", "verified_inliers"]
