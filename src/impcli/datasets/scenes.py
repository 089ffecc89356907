"""Real training data: images with depth maps and camera poses (MegaDepth-style).

Pairs of real images become a training cache with the same shards as the synthetic one
(see :mod:`impcli.datasets.cache`), so ``imp train --data`` reads both. Ground-truth matches
come from depth exactly as for synthetic scenes: reprojection, occlusion test, one-to-one
within 3 px, unmatched beyond 8 px.

Two layouts are read:

* A scene folder (any RGB-D or SfM + MVS source)::

      scene/
        cameras.txt   name fx fy cx cy r11 r12 r13 r21 r22 r23 r31 r32 r33 tx ty tz
                      (world-to-camera: X_cam = R X_world + t; one line per image)
        pairs.txt     name0 name1        (one pair per line; any layout of impcli.io.pairs)
        images/<name>
        depths/<name stem>.npy | .h5     (z-depth, 0 where unknown; an .h5 holds it as "depth")

* The ``scene_info/*.npz`` files of the D2-Net / LoFTR MegaDepth preprocessing
  (``image_paths``, ``depth_paths``, ``intrinsics``, ``poses`` and ``pair_infos`` or
  ``overlap_matrix``), with paths relative to the MegaDepth root.

Lines starting with ``#`` and blank lines are skipped. A depth map of another size than its
image is resized to it (nearest neighbour: depth must not be blended across edges).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImpError
from ..geometry.pose import intrinsics_from_array
from ..io.pairs import read_pairs, rigid_transform
from ..io.text import read_text
from .cache import CACHE_VERSION, check_spec, record_from_views, shard_name, write_shard
from .safe_npz import load_npz

PathLike = str | os.PathLike


@dataclass(frozen=True)
class View:
    """One image of a scene: where its files are and its camera (world-to-camera)."""

    image: Path
    depth: Path
    K: np.ndarray  # (3, 3), for the image as stored
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)


@dataclass(frozen=True)
class ScenePair:
    name: str
    view0: View
    view1: View

    def relative_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """T_0to1 as (R, t): X1 = R X0 + t."""
        R = self.view1.R @ self.view0.R.T
        return R, self.view1.t - R @ self.view0.t


def _require(path: Path) -> Path:
    if not path.is_file():
        raise ImpError(f"missing {path.name} in {path.parent}")
    return path


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, fields) of each line that is not blank or a comment."""
    lines = read_text(_require(path), path.name).splitlines()
    return [(i, line.split()) for i, line in enumerate(lines, 1) if line.strip() and not line.lstrip().startswith("#")]


def _depth_path(folder: Path, name: str) -> Path:
    stem = Path(name).with_suffix("")
    for ext in (".npy", ".h5"):
        candidate = folder / "depths" / stem.with_suffix(ext)
        if candidate.is_file():
            return candidate
    raise ImpError(f"no depth map for {name} in {folder / 'depths'} (expected {stem}.npy or {stem}.h5)")


def read_cameras(path: PathLike) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """cameras.txt as {name: (K, R, t)}, world-to-camera (layout in the module docstring)."""
    path = Path(path)
    cameras: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for i, row in _rows(path):
        if len(row) != 17:
            raise ImpError(f"{path} line {i}: expected a name and 16 numbers, got {len(row)} fields")
        try:
            fx, fy, cx, cy, *rt = map(float, row[1:])
        except ValueError:
            raise ImpError(f"{path} line {i}: not a number") from None
        where = f"{path} line {i}"
        try:
            K = intrinsics_from_array(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]))
        except ImpError as exc:
            raise ImpError(f"{where}: {exc}") from None
        pose = rigid_transform(np.concatenate([np.c_[np.reshape(rt[:9], (3, 3)), rt[9:]].ravel(), [0, 0, 0, 1]]),
                               where, "the pose (R, t)")
        cameras[row[0]] = (K, pose[:3, :3], pose[:3, 3])
    return cameras


def read_scene_folder(folder: PathLike) -> list[ScenePair]:
    """The pairs of a scene folder (layout in the module docstring)."""
    folder = Path(folder)
    views = {name: View(folder / "images" / name, _depth_path(folder, name), K, R, t)
             for name, (K, R, t) in read_cameras(folder / "cameras.txt").items()}
    pairs = []
    for entry in read_pairs(_require(folder / "pairs.txt")):
        missing = [n for n in entry.names if n not in views]
        if missing:
            raise ImpError(f"{folder / 'pairs.txt'} line {entry.line}: no camera for {', '.join(missing)} in cameras.txt")
        pairs.append(ScenePair(f"{folder.name}/{entry.name0}-{entry.name1}", views[entry.name0], views[entry.name1]))
    return pairs


def read_scene_info(path: PathLike, root: PathLike, min_overlap: float = 0.1,
                    max_overlap: float = 0.7) -> list[ScenePair]:
    """The pairs of one D2-Net / LoFTR MegaDepth ``scene_info`` file whose overlap lies in
    [min_overlap, max_overlap]; image and depth paths are relative to ``root``."""
    path, root = Path(path), Path(root)
    # Object arrays (paths, per-image arrays, None) without arbitrary unpickling: these files
    # come from third parties, and a pickle can run any command.
    info = load_npz(path, "scene info")
    for key in ("image_paths", "depth_paths", "intrinsics", "poses"):
        if key not in info:
            raise ImpError(f"{path} is not a MegaDepth scene info file (no {key})")
    if "pair_infos" in info:
        candidates = [(int(p[0][0]), int(p[0][1]), float(p[1])) for p in info["pair_infos"]]
    elif "overlap_matrix" in info:
        overlap = np.asarray(info["overlap_matrix"], np.float64)
        i, j = np.nonzero(np.triu(overlap, 1))
        candidates = [(int(a), int(b), float(overlap[a, b])) for a, b in zip(i, j)]
    else:
        raise ImpError(f"{path} has neither pair_infos nor overlap_matrix")

    def view(k: int) -> View:
        pose = np.asarray(info["poses"][k], np.float64)
        return View(root / str(info["image_paths"][k]), root / str(info["depth_paths"][k]),
                    np.asarray(info["intrinsics"][k], np.float64), pose[:3, :3], pose[:3, 3])

    return [ScenePair(f"{path.stem}/{a}-{b}", view(a), view(b))
            for a, b, overlap in candidates
            if min_overlap <= overlap <= max_overlap and info["image_paths"][a] is not None
            and info["image_paths"][b] is not None]


def load_depth(path: Path, size: tuple[int, int]) -> np.ndarray:
    """z-depth as float32 at the image's (width, height); 0 where unknown."""
    if not path.is_file():
        raise ImpError(f"depth map not found: {path}")
    depth: np.ndarray  # float32 throughout: cv2.resize keeps the dtype
    try:
        if path.suffix == ".h5":
            import h5py

            with h5py.File(path, "r") as f:
                depth = np.asarray(f["depth"], np.float32)
        else:
            depth = np.load(path).astype(np.float32)
    except (OSError, KeyError, ValueError) as exc:
        raise ImpError(f"cannot read depth map {path}: {exc.__class__.__name__}") from None
    if depth.ndim != 2:
        raise ImpError(f"depth map {path} has shape {depth.shape}, expected (height, width)")
    depth = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
    if (depth.shape[1], depth.shape[0]) != tuple(size):
        depth = cv2.resize(depth, tuple(int(s) for s in size), interpolation=cv2.INTER_NEAREST)
    return depth


def pair_record(pair: ScenePair, index: int, extractor, resize: int | None) -> dict:
    """Features of both images and ground truth from depth, as a cache record."""
    from ..features.base import wants_colour
    from ..io.images import load_image

    feats, depths = [], []
    for view in (pair.view0, pair.view1):
        image = load_image(view.image, resize=resize, colour=wants_colour(extractor))
        f = extractor.extract(image)  # keypoints come back in original pixels
        feats.append(f)
        depths.append(load_depth(view.depth, f.image_size))
    R, t = pair.relative_pose()
    return record_from_views(index, pair.name.split("/")[0][:16], feats[0], feats[1], depths[0], depths[1],
                             pair.view0.K, pair.view1.K, R, t)


def build_scene_cache(out_dir: PathLike, pairs: list[ScenePair], features: str = "rootsift",
                      max_keypoints: int = 1024, resize: int | None = 640, shard_size: int = 200,
                      feature_weights: PathLike | None = None, progress: bool = True,
                      on_progress: Callable[[int, int], None] | None = None, colour: bool = False,
                      detection_threshold: float | None = None) -> list[Path]:
    """Write training shards for real pairs; shards that exist are kept (the build resumes).

    ``on_progress(pairs done, pairs)`` is called after each shard (a progress bar).

    A pair whose files cannot be read is skipped with a message, not fatal: large real
    datasets always hold a few broken files.
    """
    from ..features import get_extractor, reads_colour, takes_detection_threshold

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colour = bool(colour) and reads_colour(features)
    spec = {"source": "scenes", "max_keypoints": int(max_keypoints), "resize": resize, "extractor": features,
            "version": CACHE_VERSION}
    if colour:  # recorded only when on, so that caches made before the option still match
        spec["colour"] = True
    if detection_threshold is not None and takes_detection_threshold(features):  # likewise
        spec["detection_threshold"] = detection_threshold
    # Missing weights fail before the folder is claimed as a cache.
    extractor = get_extractor(features, max_keypoints=max_keypoints, weights=feature_weights, colour=colour,
                              detection_threshold=detection_threshold)
    try:
        check_spec(out, spec)
    except ValueError as exc:
        raise ImpError(str(exc)) from None
    paths, t0 = [], time.perf_counter()
    for first in range(0, len(pairs), shard_size):
        count = min(shard_size, len(pairs) - first)
        path = out / shard_name(first, count)
        paths.append(path)
        if path.exists():
            continue
        records = []
        for index in range(first, first + count):
            try:
                records.append(pair_record(pairs[index], index, extractor, resize))
            except ImpError as exc:
                print(f"skipped {pairs[index].name}: {exc}", file=sys.stderr)
        if not records:
            paths.pop()
            continue
        write_shard(path, records)
        if on_progress:
            on_progress(first + count, len(pairs))
        if progress:
            done = first + count
            print(f"{path.name}: {len(records)} pairs, {done}/{len(pairs)} done, "
                  f"{done / (time.perf_counter() - t0):.2f} pairs/s", file=sys.stderr, flush=True)
    return paths
