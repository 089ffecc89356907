"""Running an evaluation: every method on every pair of one or more sets, into an EvalReport.

The protocol (errors, thresholds, AUC) is in :mod:`.scoring`, the methods in :mod:`.methods`.
Every method sees the same keypoints: features are extracted once per image and shared.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Union

from .. import __version__

from ..errors import ImpError
from ..features.base import Features
from ..models.imp import IMP
from .methods import (
    DEFAULT_METHODS,
    LearnedMethod,
    Method,
    build_methods,
    check_matcher_options,
    feature_extractor,
    network_of,
    parse_methods,
)
from .pairs import POSE, Pair, read_pairs
from .scoring import (
    HOMOGRAPHY_THRESHOLDS_PX,
    POSE_THRESHOLDS_DEG,
    EvalReport,
    PairRecord,
    SetReport,
    score_homography_pair,
    score_pose_pair,
    summarize,
)

PathLike = Union[str, os.PathLike]

PAIRS_FILENAME = "pairs.txt"

#: progress(set name, pairs done, pairs in the set)
ProgressCallback = Callable[[str, int, int], None]


def _pairs_path(set_dir: Path) -> Path:
    """A set is a folder holding pairs.txt, or a pairs file whose images sit beside it."""
    if set_dir.is_dir():
        return set_dir / PAIRS_FILENAME
    if set_dir.is_file():
        return set_dir
    raise ImpError(f"evaluation set not found: {set_dir}")


def _check_images(root: Path, pairs: Sequence[Pair], pairs_path: Path) -> None:
    """Fail before any work when an image is missing, naming the first line that needs it."""
    for pair in pairs:
        for name in (pair.name0, pair.name1):
            if not (root / name).is_file():
                raise ImpError(f"{pairs_path}:{pair.line}: image not found: {root / name}")


def evaluate_set(
    set_dir: PathLike,
    methods: Sequence[Method],
    extract: Callable[[Path], Features],
    progress: ProgressCallback | None = None,
) -> SetReport:
    """Evaluate every method on one set; each image's features are extracted once."""
    start = time.perf_counter()
    set_dir = Path(set_dir)
    pairs_path = _pairs_path(set_dir)
    pairs_file = read_pairs(pairs_path)
    root = pairs_path.parent
    _check_images(root, pairs_file.pairs, pairs_path)
    name = root.name if set_dir.is_dir() else pairs_path.stem
    score = score_pose_pair if pairs_file.kind == POSE else score_homography_pair
    thresholds = POSE_THRESHOLDS_DEG if pairs_file.kind == POSE else HOMOGRAPHY_THRESHOLDS_PX

    features: dict[str, Features] = {}

    def features_of(image: str) -> Features:
        if image not in features:
            features[image] = extract(root / image)
        return features[image]

    records: list[PairRecord] = []
    total = len(pairs_file.pairs)
    if progress:
        progress(name, 0, total)
    for done, pair in enumerate(pairs_file.pairs, start=1):
        f0, f1 = features_of(pair.name0), features_of(pair.name1)
        records += [score(pair, method, f0, f1) for method in methods]  # type: ignore[arg-type]
        if progress:
            progress(name, done, total)
    summaries = [summarize(m.spec.name, records, thresholds) for m in methods]
    return SetReport(
        name=name,
        path=str(set_dir),
        kind=pairs_file.kind,
        thresholds=tuple(thresholds),
        summaries=summaries,
        records=records,
        wall_time_s=time.perf_counter() - start,
    )


def evaluate(
    set_dir: Union[PathLike, Sequence[PathLike]],
    methods: Iterable[Any] = DEFAULT_METHODS,
    max_keypoints: int = 2048,
    resize: int | None = 1024,
    device: str = "cpu",
    weights: PathLike | None = None,
    progress: ProgressCallback | None = None,
    *,
    features: str = "rootsift",
    model: IMP | None = None,
    **matcher_options: Any,
) -> EvalReport:
    """Evaluate `methods` on one set folder (or several) and return the report.

    methods: names ("imp", "eimp", "mnn", "nnrt"), specs with options ("nnrt:ratio=0.9",
    "imp:early_stop=false"), or (name, options) tuples, e.g.
    ("imp-noearly", {"mode": "imp", "early_stop": False}). matcher_options (MatcherOptions
    fields such as ransac_threshold, num_blocks) apply to every method; a method's own
    options override them. `model` (a loaded IMP) takes the place of `weights`.
    """
    start = time.perf_counter()
    dirs = [set_dir] if isinstance(set_dir, (str, os.PathLike)) else list(set_dir)
    if not dirs:
        raise ImpError("no evaluation sets given")
    specs = parse_methods(methods)
    check_matcher_options(matcher_options)
    runners = build_methods(specs, features, max_keypoints, resize, device, weights, model, matcher_options)
    extract = feature_extractor(runners, features, max_keypoints, resize, device,
                                matcher_options.get("feature_weights"), bool(matcher_options.get("colour", False)),
                                matcher_options.get("detection_threshold"))
    sets = [evaluate_set(d, runners, extract, progress) for d in dirs]
    settings = {
        "impcli": __version__,
        "features": features,
        "max_keypoints": max_keypoints,
        "resize": resize,
        "device": device,
        "weights": _weights_label(runners),
        "networks": {method.spec.name: network_of(method) for method in runners if network_of(method)},
        "methods": [{"name": s.name, "base": s.base, "options": dict(s.options)} for s in specs],
        "matcher_options": dict(matcher_options),
    }
    return EvalReport(sets=sets, settings=settings, wall_time_s=time.perf_counter() - start)


def _weights_label(methods: Sequence[Method]) -> str | None:
    """Which weights the learned methods used, for the record (None for baselines only)."""
    for method in methods:
        if isinstance(method, LearnedMethod):
            path = method.matcher.weights_path
            return str(path) if path else "in-memory model"
    return None
