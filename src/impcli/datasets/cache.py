"""A training cache of synthetic pairs: features and ground truth computed once, stored in shards.

Rendering, feature extraction and ground truth cost about half a second a pair, far more
than a training step can spare, so pairs are prepared ahead into ``.npz`` shards:

``shard_<first seed>_<count>.npz`` holds the pairs of seeds ``first .. first + count - 1``
(a seed that yields no valid scene is skipped and absent from ``seeds``). Per-keypoint
arrays of all pairs are concatenated; ``offsets*`` (P + 1) slice them per pair.

=================  ===========  ==============================================
key                dtype        shape / meaning
=================  ===========  ==============================================
seeds              int64        (P,) generator seed of each pair
kinds              <U16         (P,) scene kind
image_size0/1      int32        (P, 2) (width, height)
K0, K1, R          float64      (P, 3, 3); (R, t) is T_0to1, X1 = R X0 + t
t                  float64      (P, 3)
offsets0/1         int64        (P + 1,) keypoint slices of view 0 / 1
keypoints0/1       float32      (N, 2) pixels, pixel centres at integers
scores0/1          float32      (N,)
descriptors0/1     float16      (N, D) RootSIFT
unmatched0/1       bool         (N,) keypoint has surely no counterpart
match_offsets      int64        (P + 1,) slices of ``matches``
matches            int16        (M, 2) indices into the pair's keypoints0/1
=================  ===========  ==============================================

Keypoints that are neither matched nor unmatched are "ignored" by the loss. Every shard is
written to a temporary file and renamed, so an interrupted build resumes by skipping the
shards that exist.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImpError
from .groundtruth import ground_truth_matches
from .synthetic import CameraRange, TextureBank, generate_pair, repeated_probability

CACHE_VERSION = 1
_SHARD_GLOB = "shard_*.npz"


@dataclass(frozen=True)
class CacheSpec:
    """What a cache is made of; shards from different specs must not be mixed in one folder."""

    texture_dir: str | None  # None: procedural textures only
    max_keypoints: int
    size: tuple[int, int]
    extractor: str = "rootsift"
    version: int = CACHE_VERSION
    extractor_weights: str | None = None  # learned extractors (SuperPoint) only
    cameras: CameraRange = CameraRange()
    repeated: float = 0.0  # probability of a repeated-pattern surface (TextureBank.repeated)
    colour: bool = False  # colour input for extractors that read it (ALIKED)
    detection_threshold: float | None = None  # ALIKED / SuperPoint; None: the extractor's own

    def to_json(self) -> dict:
        d: dict[str, object] = {"texture_dir": self.texture_dir, "max_keypoints": self.max_keypoints,
                                "size": list(self.size), "extractor": self.extractor, "version": self.version}
        if self.extractor_weights is not None:
            d["extractor_weights"] = self.extractor_weights
        if self.cameras != CameraRange():  # written only when set, so older caches still match
            d["baseline"] = list(self.cameras.baseline)
            d["max_rotation_deg"] = self.cameras.max_rotation_deg
            if self.cameras.gaze_offset != CameraRange().gaze_offset:
                d["gaze_offset"] = self.cameras.gaze_offset
        if self.repeated > 0.0:
            d["repeated"] = self.repeated
        if self.colour:
            d["colour"] = True
        if self.detection_threshold is not None:
            d["detection_threshold"] = self.detection_threshold
        return d


def shard_name(first_seed: int, count: int) -> str:
    return f"shard_{first_seed:09d}_{count:05d}.npz"


def _shard_plan(start_seed: int, num_pairs: int, shard_size: int) -> list[tuple[int, int]]:
    """(first seed, count) of each shard covering seeds start_seed .. start_seed + num_pairs - 1."""
    return [(s, min(shard_size, start_seed + num_pairs - s)) for s in range(start_seed, start_seed + num_pairs, shard_size)]


def _pair_record(seed: int, bank: TextureBank, extractor, spec: CacheSpec) -> dict | None:
    """Render one pair, extract features, compute ground truth; None if the seed has no scene."""
    from ..features.base import wants_colour
    from ..io.images import load_image

    try:
        pair = generate_pair(seed, bank, size=spec.size, cameras=spec.cameras)
    except RuntimeError:
        return None
    colour = wants_colour(extractor)
    f0 = extractor.extract(load_image(pair.image0, resize=None, colour=colour))
    f1 = extractor.extract(load_image(pair.image1, resize=None, colour=colour))
    return record_from_views(seed, pair.scene_kind, f0, f1, pair.depth0, pair.depth1, pair.K0, pair.K1, pair.R, pair.t)


def record_from_views(seed: int, kind: str, f0, f1, depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray, R: np.ndarray, t: np.ndarray) -> dict:
    """A cache record: both views' features and their ground truth from depth ((R, t) = T_0to1)."""
    matches, un0, un1 = ground_truth_matches(f0.keypoints, f1.keypoints, depth0, depth1, K0, K1, R, t)
    return {"seed": seed, "kind": kind, "f0": f0, "f1": f1, "K0": K0, "K1": K1, "R": R, "t": t,
            "matches": matches, "unmatched0": un0, "unmatched1": un1}


def pack_records(records: list[dict]) -> dict[str, np.ndarray]:
    """Concatenate per-pair records into the shard arrays described in the module docstring."""
    out: dict[str, np.ndarray] = {
        "seeds": np.array([r["seed"] for r in records], np.int64),
        "kinds": np.array([r["kind"] for r in records], "<U16"),
        "K0": np.array([r["K0"] for r in records], np.float64).reshape(-1, 3, 3),
        "K1": np.array([r["K1"] for r in records], np.float64).reshape(-1, 3, 3),
        "R": np.array([r["R"] for r in records], np.float64).reshape(-1, 3, 3),
        "t": np.array([r["t"] for r in records], np.float64).reshape(-1, 3),
    }
    for v in (0, 1):
        feats = [r[f"f{v}"] for r in records]
        counts = [len(f) for f in feats]
        dim = feats[0].dim if feats else 128
        out[f"image_size{v}"] = np.array([f.image_size for f in feats], np.int32).reshape(-1, 2)
        out[f"offsets{v}"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        out[f"keypoints{v}"] = np.concatenate([f.keypoints for f in feats] or [np.zeros((0, 2))]).astype(np.float32).reshape(-1, 2)
        out[f"scores{v}"] = np.concatenate([f.scores for f in feats] or [np.zeros(0)]).astype(np.float32)
        out[f"descriptors{v}"] = np.concatenate([f.descriptors for f in feats] or [np.zeros((0, dim))]).astype(np.float16).reshape(-1, dim)
        out[f"unmatched{v}"] = np.concatenate([r[f"unmatched{v}"] for r in records] or [np.zeros(0, bool)]).astype(bool)
    m = [r["matches"] for r in records]
    out["match_offsets"] = np.concatenate([[0], np.cumsum([len(x) for x in m])]).astype(np.int64)
    # int16 holds indices up to 32767: enough for any max_keypoints a cache is built with.
    out["matches"] = np.concatenate(m or [np.zeros((0, 2))]).astype(np.int16).reshape(-1, 2)
    return out


def spec_extractor(spec: CacheSpec):
    """The extractor a cache's features come from; ImpError for missing weights or an unknown model."""
    from ..features import get_extractor

    return get_extractor(spec.extractor, max_keypoints=spec.max_keypoints, weights=spec.extractor_weights,
                         colour=spec.colour, detection_threshold=spec.detection_threshold)


def build_shard(out_dir: str | Path, first_seed: int, count: int, spec: CacheSpec) -> dict:
    """Build (or skip, if it exists) one shard; returns a small summary for progress reports."""
    path = Path(out_dir) / shard_name(first_seed, count)
    if path.exists():
        return {"path": str(path), "skipped": True, "pairs": 0}
    t0 = time.perf_counter()
    bank = TextureBank(spec.texture_dir, repeated=spec.repeated)
    extractor = spec_extractor(spec)
    if spec.max_keypoints > np.iinfo(np.int16).max:
        raise ValueError("max_keypoints must fit int16 match indices")
    records = [r for r in (_pair_record(s, bank, extractor, spec) for s in range(first_seed, first_seed + count)) if r is not None]
    arrays = write_shard(path, records)
    n0 = np.diff(arrays["offsets0"])
    return {"path": str(path), "skipped": False, "pairs": len(records), "seconds": time.perf_counter() - t0,
            "mean_keypoints": float(n0.mean()) if len(n0) else 0.0,
            "mean_matches": float(np.diff(arrays["match_offsets"]).mean()) if len(records) else 0.0}


def write_shard(path: Path, records: list[dict]) -> dict[str, np.ndarray]:
    """Pack records and write them to `path` through a temporary file (no half shards)."""
    arrays = pack_records(records)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub fears a key named allow_pickle
    os.replace(tmp, path)
    return arrays


def _seeds_in(path: str) -> int:
    """How many seeds a shard covers, from its name (shard_<first seed>_<count>.npz)."""
    return int(Path(path).stem.rsplit("_", 1)[1])


def _build_shard_task(args: tuple) -> dict:
    # One OpenCV and one torch thread per worker process: the parallelism is across processes.
    # (A learned extractor's torch threads, two per worker on a 2-core machine, made a 400-pair
    # ALIKED cache crawl at over four times the time one worker took for 100 pairs.)
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    return build_shard(*args)


def check_spec(out_dir: Path, spec: dict) -> None:
    """Record what a cache folder is made of (cache.json), or refuse a folder made otherwise."""
    meta = out_dir / "cache.json"
    if meta.exists():
        old = json.loads(meta.read_text())
        if old != spec:
            raise ValueError(f"{out_dir} holds a cache built with {old}, not {spec}; use another folder")
    else:
        tmp = meta.with_name(meta.name + ".tmp")
        tmp.write_text(json.dumps(spec, indent=2))
        os.replace(tmp, meta)


def recorded_weights(weights: str | Path | None) -> str | None:
    """How a cache records the extractor's weights: an existing file by its absolute path; anything
    else (a published model's name, such as aliked-n16rot) as given, for the extractor to look up."""
    if not weights:
        return None
    path = Path(weights)
    return str(path.resolve()) if path.exists() else str(weights)


def build_cache(out_dir: str | Path, start_seed: int, num_pairs: int, workers: int = 1, max_keypoints: int = 1024,
                texture_dir: str | Path | None = None, shard_size: int = 200, progress: bool = True,
                size: tuple[int, int] = (640, 480), extractor: str = "rootsift",
                extractor_weights: str | Path | None = None, cameras: CameraRange = CameraRange(),
                repeated: float = 0.0, on_progress: Callable[[int, int], None] | None = None,
                colour: bool = False, detection_threshold: float | None = None) -> list[Path]:
    """Build the shards for seeds ``start_seed .. start_seed + num_pairs - 1``; returns their paths.

    ``cameras`` sets the baselines and rotations of the pairs (a wide-baseline set, say);
    ``repeated`` the probability that a surface carries a repeated pattern (facades, tiles);
    ``texture_dir`` a folder of photographs, or None for procedural textures only; ``colour``
    gives extractors that read colour (ALIKED) the rendered colour images (recorded in
    cache.json only when on, and only for such an extractor); ``detection_threshold`` is the
    learned detectors' keypoint threshold (None: theirs; recorded only when given, and not for
    RootSIFT, which ignores it).

    Each shard is a fixed range of seeds, so the cache is identical whatever ``workers`` is,
    and an interrupted build resumes where it stopped (existing shards are skipped).
    ``progress`` prints a line per shard on stderr; ``on_progress(seeds done, seeds)`` is
    called after each shard instead, for a progress bar.
    """
    from ..features import reads_colour, takes_detection_threshold

    repeated = repeated_probability(repeated)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # No folder: procedural textures only, recorded as null so no folder can match it.
    tex = str(Path(texture_dir).resolve()) if texture_dir is not None else None
    spec = CacheSpec(tex, int(max_keypoints), (int(size[0]), int(size[1])), extractor=extractor,
                     extractor_weights=recorded_weights(extractor_weights),
                     cameras=cameras, repeated=repeated, colour=bool(colour) and reads_colour(extractor),
                     detection_threshold=detection_threshold if takes_detection_threshold(extractor) else None)
    spec_extractor(spec)  # missing weights fail here, before the folder is claimed as a cache
    check_spec(out, spec.to_json())
    plan = _shard_plan(int(start_seed), int(num_pairs), int(shard_size))
    tasks = [(str(out), first, count, spec) for first, count in plan]
    t0 = time.perf_counter()
    done_pairs = done_seeds = 0
    paths = []
    if on_progress:
        on_progress(0, int(num_pairs))

    def report(i: int, summary: dict) -> None:
        nonlocal done_pairs, done_seeds
        paths.append(Path(summary["path"]))
        done_seeds += _seeds_in(summary["path"])
        if on_progress:
            on_progress(done_seeds, int(num_pairs))
        if not progress:
            return
        name = Path(summary["path"]).name
        if summary["skipped"]:
            print(f"[{i}/{len(tasks)}] {name}: exists, skipped", file=sys.stderr, flush=True)
            return
        done_pairs += summary["pairs"]
        rate = done_pairs / max(time.perf_counter() - t0, 1e-9)
        print(f"[{i}/{len(tasks)}] {name}: {summary['pairs']} pairs in {summary['seconds']:.0f}s, "
              f"{summary['mean_keypoints']:.0f} kpts, {summary['mean_matches']:.0f} matches a pair; "
              f"{rate:.2f} pairs/s overall", file=sys.stderr, flush=True)

    if workers <= 1:
        previous = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            for i, task in enumerate(tasks, 1):
                report(i, build_shard(*task))
        finally:
            cv2.setNumThreads(previous)
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for i, summary in enumerate(pool.imap_unordered(_build_shard_task, tasks), 1):
                report(i, summary)
    return sorted(paths)


_PER_PAIR = {"seeds": (), "image_size0": (2,), "image_size1": (2,), "K0": (3, 3), "K1": (3, 3), "R": (3, 3),
             "t": (3,)}
_PER_KEYPOINT = {"keypoints": (2,), "scores": (), "unmatched": ()}


def _damaged_shard(path: Path, what: str) -> ImpError:
    return ImpError(f"training cache shard {path} is damaged ({what}); delete it and build the cache again")


def _read_shard(path: Path, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a shard (all, or `keys`), without pickles; ImpError for a damaged file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys or () if k not in z.files]
            if missing:
                raise _damaged_shard(path, f"no {missing[0]}")
            return {k: z[k] for k in (keys or z.files)}
    except ImpError:
        raise
    except Exception as exc:  # noqa: BLE001 - zipfile and numpy raise many types for a bad file
        raise _damaged_shard(path, f"{type(exc).__name__}: {exc}".splitlines()[0]) from None


def check_shard(path: Path, z: dict[str, np.ndarray]) -> None:
    """ImpError unless the shard's arrays fit the layout of the module docstring: every key,
    shapes that agree, finite numbers, slices in order and match indices inside their pair."""
    for key in [*_PER_PAIR, "match_offsets", "matches"] + [f"{k}{v}" for k in (*_PER_KEYPOINT, "offsets",
                                                                          "descriptors") for v in (0, 1)]:
        if key not in z:
            raise _damaged_shard(path, f"no {key}")
        if z[key].ndim == 0:
            raise _damaged_shard(path, f"{key} is a single value, not an array")
        if z[key].dtype.kind not in "biuf":
            raise _damaged_shard(path, f"{key} holds {z[key].dtype}, not numbers")
        if z[key].dtype.kind == "f" and not np.all(np.isfinite(z[key])):
            raise _damaged_shard(path, f"{key} holds NaN or infinite values")
    pairs = len(z["seeds"])
    for key, shape in _PER_PAIR.items():
        if z[key].shape != (pairs, *shape):
            raise _damaged_shard(path, f"{key} has shape {z[key].shape}, not {(pairs, *shape)}")
    counts = {}
    for v in (0, 1):
        points = len(z[f"keypoints{v}"])
        counts[v] = _slices(path, z[f"offsets{v}"], pairs, points, f"offsets{v}")
        for key, shape in _PER_KEYPOINT.items():
            if z[f"{key}{v}"].shape != (points, *shape):
                raise _damaged_shard(path, f"{key}{v} has shape {z[f'{key}{v}'].shape}, not {(points, *shape)}")
        if z[f"descriptors{v}"].ndim != 2 or len(z[f"descriptors{v}"]) != points:
            raise _damaged_shard(path, f"descriptors{v} has shape {z[f'descriptors{v}'].shape}")
    matches = z["matches"]
    if matches.ndim != 2 or matches.shape[1] != 2 or matches.dtype.kind not in "iu":
        raise _damaged_shard(path, f"matches has shape {matches.shape} and type {matches.dtype}")
    per_pair = _slices(path, z["match_offsets"], pairs, len(matches), "match_offsets")
    owner = np.repeat(np.arange(pairs), per_pair)
    for v in (0, 1):
        if len(matches) and (matches[:, v].min() < 0 or np.any(matches[:, v] >= counts[v][owner])):
            raise _damaged_shard(path, f"matches index keypoints{v} outside their pair")


def _slices(path: Path, offsets: np.ndarray, pairs: int, total: int, name: str) -> np.ndarray:
    """The per-pair counts that `offsets` (P + 1, from 0 to `total`, in order) slice."""
    if offsets.shape != (pairs + 1,) or offsets.dtype.kind not in "iu":
        raise _damaged_shard(path, f"{name} has shape {offsets.shape} and type {offsets.dtype}")
    counts = np.diff(offsets.astype(np.int64))
    if offsets[0] != 0 or offsets[-1] != total or np.any(counts < 0):
        raise _damaged_shard(path, f"{name} does not slice its {total} rows in order")
    return counts


class CachedPairs:
    """Random access to the pairs of a cache folder, as dicts of numpy arrays.

    Shards are read whole on first use and kept (at most ``max_shards_in_memory`` of them,
    least recently used dropped first; None keeps all: about 0.5 MB a pair at 1024 keypoints).
    """

    def __init__(self, root: str | Path, max_shards_in_memory: int | None = None):
        self.root = Path(root)
        self.shards: list[Path] = []
        self.seeds: list[int] = []
        self._index: list[tuple[int, int]] = []
        self._loaded: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._max = max_shards_in_memory
        self.refresh()
        if not self.shards:
            raise FileNotFoundError(f"no cache shards ({_SHARD_GLOB}) in {self.root}")

    def refresh(self) -> int:
        """Add shards written since the last look (a cache still being built); returns how many.

        New pairs get the next indices, so indices already handed out stay valid.
        """
        known = set(self.shards)
        new = sorted(p for p in self.root.glob(_SHARD_GLOB) if p not in known)
        for path in new:
            seeds = _read_shard(path, ("seeds",))["seeds"]
            if seeds.ndim != 1 or seeds.dtype.kind not in "iu":
                raise _damaged_shard(path, f"seeds has shape {seeds.shape} and type {seeds.dtype}")
            s = len(self.shards)
            self.shards.append(path)
            self._index += [(s, i) for i in range(len(seeds))]
            self.seeds += [int(x) for x in seeds]
        return len(new)

    def __len__(self) -> int:
        return len(self._index)

    def _shard(self, s: int) -> dict[str, np.ndarray]:
        data = self._loaded.get(s)
        if data is None:
            data = _read_shard(self.shards[s])
            check_shard(self.shards[s], data)
            self._loaded[s] = data
            if self._max is not None and len(self._loaded) > self._max:
                self._loaded.popitem(last=False)
        else:
            self._loaded.move_to_end(s)
        return data

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        """Pair ``index``: keypoints0/1 (N, 2), scores0/1, descriptors0/1 (N, D) float32,
        image_size0/1 (w, h), K0, K1, R, t, matches (M, 2) int64, unmatched0/1 bool, seed."""
        if index < 0:
            index += len(self)
        s, i = self._index[index]
        z = self._shard(s)
        item: dict[str, np.ndarray] = {}
        for v in (0, 1):
            a, b = z[f"offsets{v}"][i], z[f"offsets{v}"][i + 1]
            item[f"keypoints{v}"] = z[f"keypoints{v}"][a:b]
            item[f"scores{v}"] = z[f"scores{v}"][a:b]
            item[f"descriptors{v}"] = z[f"descriptors{v}"][a:b].astype(np.float32)
            item[f"unmatched{v}"] = z[f"unmatched{v}"][a:b]
            item[f"image_size{v}"] = z[f"image_size{v}"][i]
        a, b = z["match_offsets"][i], z["match_offsets"][i + 1]
        item["matches"] = z["matches"][a:b].astype(np.int64)
        for key in ("K0", "K1", "R", "t"):
            item[key] = z[key][i]
        item["seed"] = np.int64(z["seeds"][i])
        return item


class ConcatPairs:
    """Several caches read as one sequence, in order (a default and a wide-baseline set, say)."""

    def __init__(self, parts: list[CachedPairs]):
        if not parts:
            raise ValueError("no caches to concatenate")
        self.parts = list(parts)

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if index < 0:
            index += len(self)
        for part in self.parts:
            if index < len(part):
                return part[index]
            index -= len(part)
        raise IndexError("pair index out of range")


def load_cache(root: str | Path, max_shards_in_memory: int | None = None) -> CachedPairs:
    """Open a cache folder built by :func:`build_cache`."""
    return CachedPairs(root, max_shards_in_memory)
