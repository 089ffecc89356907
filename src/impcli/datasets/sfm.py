"""Training labels from a Structure-from-Motion model: real pairs without depth maps.

A reconstruction made from OUR keypoints (the batch engine's COLMAP export, then pycolmap's
mapper) knows, for every triangulated keypoint, its 3D point and every other keypoint of the
same track. That is ground truth on real photographs:

- a keypoint pair in one track, both reprojecting within `match_px` of their 3D point, is a
  match, even when direct matching never linked the two views (tracks link them through the
  views between);
- a triangulated keypoint whose 3D point lands outside the other image, behind it, or inside it
  with no keypoint within `unmatched_px`, has surely no counterpart: unmatched;
- everything else (untriangulated keypoints, points near a keypoint of another track) is ignored
  by the loss.

Poses and intrinsics of the model give the pose-consistency terms as for synthetic pairs.
Pairs are drawn across relative rotation, so that wide pairs are as present as easy ones.

Coordinates: COLMAP puts pixel centres at 0.5, this project at 0 (`io/colmap.py`). The model is
read in COLMAP's convention and every array that leaves this module is in ours.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import ImpError
from ..geometry.pose import angle_error_rotation
from ..io.colmap import COLMAP_OFFSET
from ..reconstruction.scoring import CameraPose, relative_pose
#: Camera models whose projection `SfmView.project` implements (pycolmap's names).
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL")
#: Relative-rotation bins (degrees) that pair sampling draws from evenly.
ROTATION_BINS = (0.0, 10.0, 20.0, 40.0, 180.0)


@dataclass
class SfmView:
    """One registered image of a model, in COLMAP's pixel convention.

    pose: world-to-camera (X_cam = R X_world + t). point_ids: (N,) the 3D point of each
    keypoint, -1 where none. keypoints: (N, 2) the model's 2D points.
    """

    name: str
    model: str
    params: np.ndarray
    size: tuple[int, int]
    pose: CameraPose
    keypoints: np.ndarray
    point_ids: np.ndarray

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ImpError(f"camera model {self.model} of {self.name} is not supported; "
                           f"map with one of {', '.join(CAMERA_MODELS)}")

    @property
    def K(self) -> np.ndarray:
        """Pinhole intrinsics in this project's convention (distortion, if any, left out)."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0.0, cx - COLMAP_OFFSET], [0.0, fy, cy - COLMAP_OFFSET], [0.0, 0.0, 1.0]])

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (M, 3) -> pixels (M, 2) in COLMAP's convention, and a mask of those in front."""
        cam = X @ np.asarray(self.pose.R).T + np.asarray(self.pose.t).reshape(3)
        depth = cam[:, 2]
        front = depth > 1e-9
        xy = cam[:, :2] / np.where(front, depth, 1.0)[:, None]
        p = self.params
        if self.model in ("SIMPLE_RADIAL", "RADIAL"):
            r2 = (xy**2).sum(1, keepdims=True)
            k2 = p[4] if self.model == "RADIAL" else 0.0
            xy = xy * (1.0 + p[3] * r2 + k2 * r2**2)
        K = self.K
        uv = xy * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]]) + COLMAP_OFFSET
        return uv, front

    def inside(self, uv: np.ndarray) -> np.ndarray:
        w, h = self.size
        return (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] <= h)


@dataclass
class SfmModel:
    """Registered views and their 3D points (id -> xyz), the part of a model labelling needs."""

    views: dict[str, SfmView]
    points: dict[int, np.ndarray]

    def xyz(self, ids: np.ndarray) -> np.ndarray:
        return np.array([self.points[int(i)] for i in ids], np.float64).reshape(-1, 3)


@dataclass
class PairLabels:
    """Labels of one pair, in index space of the two views' keypoints."""

    matches: np.ndarray  # (M, 2) int64
    unmatched0: np.ndarray  # (N0,) bool
    unmatched1: np.ndarray  # (N1,) bool


def _reprojects(view: SfmView, model: SfmModel, thresh: float) -> np.ndarray:
    """Mask of keypoints that have a 3D point reprojecting within `thresh` px of them."""
    ok = np.zeros(len(view.keypoints), bool)
    has = np.flatnonzero(view.point_ids >= 0)
    if len(has):
        uv, front = view.project(model.xyz(view.point_ids[has]))
        ok[has] = front & (np.linalg.norm(uv - view.keypoints[has], axis=1) <= thresh)
    return ok


def _unmatched(src: SfmView, dst: SfmView, model: SfmModel, good: np.ndarray, partner: np.ndarray,
               radius: float) -> np.ndarray:
    """Keypoints of `src` that surely have no counterpart in `dst`."""
    out = np.zeros(len(src.keypoints), bool)
    idx = np.flatnonzero(good & (partner < 0))
    if not len(idx):
        return out
    uv, front = dst.project(model.xyz(src.point_ids[idx]))
    visible = front & dst.inside(uv)
    if len(dst.keypoints):
        # Nearest keypoint of dst to each projection (chunks keep the distance matrix small).
        nearest = np.empty(len(idx))
        for s in range(0, len(idx), 1024):
            d = np.linalg.norm(uv[s:s + 1024, None, :] - dst.keypoints[None, :, :], axis=2)
            nearest[s:s + 1024] = d.min(1)
    else:
        nearest = np.full(len(idx), np.inf)
    out[idx] = ~visible | (nearest > radius)
    return out


def label_pair(model: SfmModel, name0: str, name1: str, match_px: float = 3.0,
               unmatched_px: float = 8.0) -> PairLabels:
    """Matches and unmatched keypoints of one pair of registered views, from the model's tracks."""
    v0, v1 = model.views[name0], model.views[name1]
    good0, good1 = _reprojects(v0, model, match_px), _reprojects(v1, model, match_px)
    # Keypoint of v1 observing each 3D point (COLMAP keeps at most one per image and track).
    where1 = {int(p): k for k, p in enumerate(v1.point_ids) if p >= 0 and good1[k]}
    partner0 = np.full(len(v0.keypoints), -1, np.int64)
    for a in np.flatnonzero(good0):
        partner0[a] = where1.get(int(v0.point_ids[a]), -1)
    matches = np.stack([np.flatnonzero(partner0 >= 0), partner0[partner0 >= 0]], 1).astype(np.int64)
    partner1 = np.full(len(v1.keypoints), -1, np.int64)
    partner1[matches[:, 1]] = matches[:, 0]
    return PairLabels(matches=matches.reshape(-1, 2),
                      unmatched0=_unmatched(v0, v1, model, good0, partner0, unmatched_px),
                      unmatched1=_unmatched(v1, v0, model, good1, partner1, unmatched_px))


@dataclass
class PairCandidate:
    name0: str
    name1: str
    shared_points: int
    rotation_deg: float


def covisible_pairs(model: SfmModel, min_shared: int = 30) -> list[PairCandidate]:
    """Every pair of views sharing at least `min_shared` 3D points, with its relative rotation."""
    names = sorted(model.views)
    point_sets = {n: set(int(p) for p in model.views[n].point_ids if p >= 0) for n in names}
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            shared = len(point_sets[a] & point_sets[b])
            if shared >= min_shared:
                R, _ = relative_pose(model.views[a].pose, model.views[b].pose)
                out.append(PairCandidate(a, b, shared, angle_error_rotation(R, np.eye(3))))
    return out


def draw_pairs(candidates: Sequence[PairCandidate], max_pairs: int, seed: int = 0,
               bins: Sequence[float] = ROTATION_BINS) -> list[PairCandidate]:
    """Up to `max_pairs` candidates drawn evenly across rotation bins (round robin, seeded).

    Unpicked bins hand their share to the others, so a scene of small rotations still gives
    all the pairs it has.
    """
    rng = np.random.default_rng(seed)
    groups: list[list[PairCandidate]] = [[] for _ in range(len(bins) - 1)]
    for c in candidates:
        k = int(np.clip(np.searchsorted(bins, c.rotation_deg, side="right") - 1, 0, len(groups) - 1))
        groups[k].append(c)
    for g in groups:
        rng.shuffle(g)
    picked: list[PairCandidate] = []
    while len(picked) < max_pairs and any(groups):
        for g in groups:
            if g and len(picked) < max_pairs:
                picked.append(g.pop())
    return sorted(picked, key=lambda c: (c.name0, c.name1))


def model_from_pycolmap(reconstruction: Any) -> SfmModel:
    """An SfmModel from a pycolmap.Reconstruction (registered images only)."""
    from ..reconstruction.mapping import model_poses

    views: dict[str, SfmView] = {}
    poses = model_poses(reconstruction)
    for image in reconstruction.images.values():
        if image.name not in poses:
            continue
        camera = reconstruction.cameras[image.camera_id]
        points2D = image.points2D
        keypoints = np.array([p.xy for p in points2D], np.float64).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in points2D], np.int64)
        views[image.name] = SfmView(
            name=image.name, model=camera.model.name, params=np.asarray(camera.params, np.float64),
            size=(int(camera.width), int(camera.height)), pose=poses[image.name],
            keypoints=keypoints, point_ids=ids)
    points = {int(i): np.asarray(p.xyz, np.float64) for i, p in reconstruction.points3D.items()}
    return SfmModel(views, points)


def sfm_records(model: SfmModel, pairs: Sequence[PairCandidate], features: Callable[[str], Any],
                kind: str = "sfm", first_index: int = 0, match_px: float = 3.0,
                unmatched_px: float = 8.0) -> list[dict]:
    """Cache records (datasets.cache.pack_records' input) for `pairs`.

    `features(name)` returns the image's Features in THIS project's convention, the same
    keypoints, in the same order, that the model's 2D points were imported from; a view whose
    keypoints differ is refused, since its labels would point at other keypoints.
    """
    records = []
    for index, pair in enumerate(pairs, first_index):
        f0, f1 = features(pair.name0), features(pair.name1)
        for f, name in ((f0, pair.name0), (f1, pair.name1)):
            _check_same_keypoints(f.keypoints, model.views[name])
        labels = label_pair(model, pair.name0, pair.name1, match_px, unmatched_px)
        v0, v1 = model.views[pair.name0], model.views[pair.name1]
        R, t = relative_pose(v0.pose, v1.pose)
        records.append({"seed": index, "kind": kind[:16], "f0": f0, "f1": f1, "K0": v0.K, "K1": v1.K,
                        "R": R, "t": t, "matches": labels.matches, "unmatched0": labels.unmatched0,
                        "unmatched1": labels.unmatched1})
    return records


def _check_same_keypoints(ours: np.ndarray, view: SfmView) -> None:
    theirs = view.keypoints - COLMAP_OFFSET
    if len(ours) != len(theirs) or (len(ours) and np.abs(np.asarray(ours, np.float64) - theirs).max() > 0.01):
        raise ImpError(f"the keypoints of {view.name} are not those the model was built from; "
                       "label with the features file the reconstruction imported")


def write_sfm_cache(out_dir: str | Path, records: list[dict], spec: dict, shard_size: int = 200) -> list[Path]:
    """Write records as training shards (the trainer's format) under a recorded spec."""
    from .cache import check_spec, shard_name, write_shard

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    try:
        check_spec(out, {"source": "sfm", **spec})
    except ValueError as exc:
        raise ImpError(str(exc)) from None
    paths = []
    for first in range(0, len(records), shard_size):
        chunk = records[first:first + shard_size]
        path = out / shard_name(first, len(chunk))
        if not path.exists():
            write_shard(path, chunk)
        paths.append(path)
    return paths


@dataclass
class SfmSceneReport:
    """What labelling one photo folder produced (one row of `imp data sfm`'s table)."""

    scene: str
    images: int
    registered: int
    points: int
    candidate_pairs: int
    pairs: int
    matches_per_pair: float
    unmatched_per_pair: float
    reconstruct_s: float
    label_s: float
    cache: str
    # The two images of each labelled pair, in the cache's order (pair i has seed i): what a
    # split into training and held-out images needs, since the cache stores no names.
    pair_names: list[tuple[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def build_sfm_cache(photos: str | Path, cache: str | Path, work: str | Path, matcher: Any = None, *,
                    pairs: str = "exhaustive", max_pairs: int = 400, min_shared: int = 30, seed: int = 0,
                    match_px: float = 3.0, unmatched_px: float = 8.0, mapper: Any = None,
                    progress: Any = None, reference: str | Path | None = None) -> SfmSceneReport:
    """Reconstruct a photo folder (in `work`, resumable) and write its labelled pairs to `cache`.

    `matcher`: a Matcher, MatcherOptions or keyword arguments for one; its features are the
    cache's features (extracted once, for the reconstruction and the labels alike).
    `mapper`: reconstruction.MapperOptions (one thread makes the model reproducible).
    `reference`: a COLMAP model of the folder whose cameras are kept: our matches are only
    triangulated into it, nothing is mapped (the way to label a second feature type on the
    cameras of a first).
    """
    import time

    from ..batch import FEATURES_FILE, FeatureStore
    from ..batch.runner import as_matcher
    from ..reconstruction import MapperOptions, reconstruct
    from ..reconstruction.mapping import import_pycolmap

    pycolmap = import_pycolmap()
    photos, work = Path(photos), Path(work)
    start = time.perf_counter()
    # The labels keep pair matching's defaults (pose-guided matching on), not a reconstruction's:
    # the caches built so far were made that way, and a label needs 3 px, not bundle-adjustment precision.
    run = reconstruct(photos, work, as_matcher(matcher), pairs=pairs, mapper=mapper or MapperOptions(), progress=progress,
                      reference=reference)
    reconstruct_s = time.perf_counter() - start

    start = time.perf_counter()
    model = model_from_pycolmap(pycolmap.Reconstruction(str(run.mapping.model_dir)))
    candidates = covisible_pairs(model, min_shared)
    picked = draw_pairs(candidates, max_pairs, seed)
    if not picked:
        raise ImpError(f"{photos}: no registered pair shares {min_shared} 3D points; nothing to label")
    store = FeatureStore.open(work / FEATURES_FILE)
    records = sfm_records(model, picked, store.read, kind=photos.name, match_px=match_px, unmatched_px=unmatched_px)
    settings = store.settings
    spec = {"scene": photos.name, "extractor": settings["features"],
            "max_keypoints": settings.get("max_keypoints"), "resize": settings.get("resize"),
            "pairs": pairs, "max_pairs": max_pairs, "min_shared": min_shared, "seed": seed,
            "match_px": match_px, "unmatched_px": unmatched_px}
    if settings.get("colour"):
        spec["colour"] = True
    if settings.get("detection_threshold") is not None:
        spec["detection_threshold"] = settings["detection_threshold"]
    if reference is not None:
        spec["reference"] = str(reference)
    write_sfm_cache(cache, records, spec)
    return SfmSceneReport(
        scene=photos.name, images=run.mapping.images, registered=run.mapping.registered, points=run.mapping.points,
        candidate_pairs=len(candidates), pairs=len(records),
        matches_per_pair=float(np.mean([len(r["matches"]) for r in records])),
        unmatched_per_pair=float(np.mean([r["unmatched0"].sum() + r["unmatched1"].sum() for r in records])),
        reconstruct_s=reconstruct_s, label_s=time.perf_counter() - start, cache=str(cache),
        pair_names=[(c.name0, c.name1) for c in picked])
