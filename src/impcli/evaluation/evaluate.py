"""Accuracy of matchers on image pairs with ground truth: relative pose or homography.

The protocol follows SuperGlue's evaluation (match_pairs.py), per pair:

* Pose pairs. The pose (R, t) comes from the method's final robust estimate with the
  ground-truth intrinsics; its error is max(rotation error, translation-direction error)
  in degrees, summarised as the exact AUC at 5 / 10 / 20 degrees. A match is correct when
  its symmetric epipolar error under the true pose is below 5e-4 (normalised coordinates).
* Homography pairs. H is estimated from the method's matches; its error is the mean
  distance of the four image corners mapped by the estimate and by the truth, summarised
  as the AUC at 3 / 5 / 10 px. A match is correct when the true H maps it within 3 px.
* Precision = correct / matches (0 without matches); matching score = correct / keypoints
  of image 0. Both are averaged over pairs.
* A failed estimate is an infinite error: it lowers the AUC and is never skipped.

Every method sees the same keypoints: features are extracted once per image and shared.
The baselines go through the same robust estimator, with the same threshold, as IMP.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Union

import numpy as np

from .. import ImpError, __version__
from ..features import get_extractor
from ..features.base import Features
from ..geometry.epipolar import symmetric_epipolar_distance
from ..geometry.homography import corner_error, warp_points
from ..geometry.metrics import pose_auc
from ..geometry.pose import relative_pose_error
from ..io.images import load_image
from ..models.imp import IMP
from ..models.nearest_neighbor import mutual_nn, nn_ratio
from ..pipeline.geometry import estimate_pose, ransac_threshold_px
from ..devices import resolve_device
from ..pipeline.matcher import Matcher
from ..pipeline.options import MatcherOptions
from ..robust import estimate_homography
from .pairs import POSE, HomographyPair, Pair, PosePair, read_pairs

PathLike = Union[str, os.PathLike]

POSE_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
HOMOGRAPHY_THRESHOLDS_PX = (3.0, 5.0, 10.0)
#: SuperGlue's threshold on the symmetric epipolar error (normalised coordinates).
EPIPOLAR_THRESHOLD = 5e-4
#: A homography match is correct within this many pixels of its true position in image 1.
REPROJECTION_THRESHOLD_PX = 3.0

LEARNED = ("imp", "eimp")
BASELINES = ("mnn", "nnrt")
DEFAULT_METHODS = ("imp", "eimp", "mnn", "nnrt")
PAIRS_FILENAME = "pairs.txt"

# Options that must be the same for every method, or the keypoints would differ.
_SHARED_OPTIONS = {"features", "mode", "max_keypoints", "resize", "device"}
_LEARNED_OPTIONS = {f.name for f in fields(MatcherOptions)} - _SHARED_OPTIONS
_BASELINE_OPTIONS = {"mnn": set(), "nnrt": {"ratio", "mutual"}}

#: progress(set name, pairs done, pairs in the set)
ProgressCallback = Callable[[str, int, int], None]


# --------------------------------------------------------------------------------------
# Methods
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MethodSpec:
    """A method to evaluate: a display name, a base method and its options."""

    name: str
    base: str  # one of LEARNED or BASELINES
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def learned(self) -> bool:
        return self.base in LEARNED


def parse_value(text: str) -> Any:
    """'true' / 'false' / 'none', an int, a float, or the text itself."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def _check_options(name: str, base: str, options: dict[str, Any]) -> None:
    allowed = _LEARNED_OPTIONS if base in LEARNED else _BASELINE_OPTIONS[base]
    unknown = sorted(set(options) - allowed)
    if unknown:
        hint = ", ".join(sorted(allowed)) or "none"
        raise ImpError(f"method {name!r}: unknown option(s) {', '.join(unknown)} for {base} (allowed: {hint})")


def parse_method(spec: Union[str, tuple[str, dict[str, Any]], MethodSpec]) -> MethodSpec:
    """A method from "imp", "nnrt:ratio=0.9", "imp:early_stop=false:pose_guided=false",
    or a (name, options) tuple such as ("imp-noearly", {"mode": "imp", "early_stop": False})."""
    if isinstance(spec, MethodSpec):
        name, base, options = spec.name, spec.base, dict(spec.options)
    elif isinstance(spec, str):
        name = spec.strip()
        base, *assignments = [part.strip() for part in name.split(":")]
        options = {}
        for assignment in assignments:
            key, sep, value = assignment.partition("=")
            if not sep or not key.strip():
                raise ImpError(f"method {spec!r}: expected option=value, got {assignment!r}")
            options[key.strip()] = parse_value(value)
    elif isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[1], dict):
        name, options = str(spec[0]), dict(spec[1])
        base = str(options.pop("mode", name))
    else:
        raise ImpError(f"cannot read a method from {spec!r}; give a name or a (name, options) tuple")
    base = base.lower()
    if base not in LEARNED + BASELINES:
        raise ImpError(f"method {name!r}: unknown method {base!r}; choose from {', '.join(LEARNED + BASELINES)}")
    _check_options(name, base, options)
    return MethodSpec(name=name, base=base, options=options)


def parse_methods(specs: Union[str, Iterable[Any]]) -> list[MethodSpec]:
    """parse_method for each (a string is a comma-separated list); a name may appear only once."""
    if isinstance(specs, str):
        specs = [part for part in specs.split(",") if part.strip()]
    methods = [parse_method(s) for s in specs]
    if not methods:
        raise ImpError("no methods to evaluate")
    names = [m.name for m in methods]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ImpError(f"method names must be unique: {', '.join(repeated)}")
    return methods


@dataclass
class Outcome:
    """What a method produced for one pair; R, t only when intrinsics were given."""

    matches: np.ndarray
    R: np.ndarray | None
    t: np.ndarray | None
    blocks: int
    time_s: float
    flags: list[str] = field(default_factory=list)


class LearnedMethod:
    """IMP or EIMP through the Matcher: its own loop, final estimate and timing."""

    def __init__(self, spec: MethodSpec, matcher: Matcher):
        self.spec = spec
        self.matcher = matcher

    def match(self, f0: Features, f1: Features, K0: np.ndarray | None, K1: np.ndarray | None) -> Outcome:
        result = self.matcher.match_features(f0, f1, K0, K1)
        blocks = sum(1 for entry in result.iterations if "block" in entry)
        return Outcome(result.matches, result.R, result.t, blocks, result.timing["match_s"], list(result.flags))


class BaselineMethod:
    """Mutual NN or NN + ratio test, then the same robust estimator as the Matcher."""

    def __init__(self, spec: MethodSpec, options: MatcherOptions, device: str):
        self.spec = spec
        self.options = options
        self.device = resolve_device(device)

    def _nearest_neighbours(self, f0: Features, f1: Features) -> np.ndarray:
        if self.spec.base == "mnn":
            matches, _ = mutual_nn(f0.descriptors, f1.descriptors, device=self.device)
        else:
            ratio = float(self.spec.options.get("ratio", 0.8))
            mutual = bool(self.spec.options.get("mutual", False))
            matches, _ = nn_ratio(f0.descriptors, f1.descriptors, ratio=ratio, mutual=mutual, device=self.device)
        return matches

    def match(self, f0: Features, f1: Features, K0: np.ndarray | None, K1: np.ndarray | None) -> Outcome:
        start = time.perf_counter()
        matches = self._nearest_neighbours(f0, f1)
        R = t = None
        flags: list[str] = []
        if K0 is not None and K1 is not None:
            x0, x1 = f0.keypoints[matches[:, 0]], f1.keypoints[matches[:, 1]]
            threshold = ransac_threshold_px(f0.image_size, f1.image_size, self.options.ransac_threshold)
            estimate = estimate_pose(
                x0, x1, f0.image_size, f1.image_size, K0, K1, threshold, self.options.ransac_confidence
            )
            R, t = estimate.geometry.R, estimate.geometry.t
            if estimate.geometry.flag:
                flags.append(f"no_geometry:{estimate.geometry.flag}")
        return Outcome(matches, R, t, 0, time.perf_counter() - start, flags)


Method = Union[LearnedMethod, BaselineMethod]


# --------------------------------------------------------------------------------------
# Per-pair metrics
# --------------------------------------------------------------------------------------


@dataclass
class PairRecord:
    """One method on one pair. `error` is what the AUC integrates: max(err_R, err_t) in
    degrees for poses, the mean corner error in pixels for homographies; inf = failure."""

    name0: str
    name1: str
    method: str
    error: float
    precision: float
    matching_score: float
    num_keypoints0: int
    num_keypoints1: int
    num_matches: int
    num_correct: int
    blocks: int
    time_s: float
    error_R: float | None = None
    error_t: float | None = None
    flags: list[str] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        return not math.isfinite(self.error)


def _matched_points(f0: Features, f1: Features, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    return f0.keypoints[matches[:, 0]].astype(np.float64), f1.keypoints[matches[:, 1]].astype(np.float64)


def _finite_or_inf(value: float) -> float:
    return float(value) if math.isfinite(value) else math.inf


def _record(pair: Pair, method: str, f0: Features, f1: Features, out: Outcome, correct: np.ndarray,
            error: float, time_s: float, **extra: Any) -> PairRecord:
    num_correct = int(np.count_nonzero(correct))
    return PairRecord(
        name0=pair.name0,
        name1=pair.name1,
        method=method,
        error=_finite_or_inf(error),
        precision=num_correct / len(correct) if len(correct) else 0.0,
        matching_score=num_correct / len(f0) if len(f0) else 0.0,
        num_keypoints0=len(f0),
        num_keypoints1=len(f1),
        num_matches=len(correct),
        num_correct=num_correct,
        blocks=out.blocks,
        time_s=time_s,
        flags=list(out.flags),
        **extra,
    )


def score_pose_pair(pair: PosePair, method: Method, f0: Features, f1: Features) -> PairRecord:
    """Run `method` with the true intrinsics and score its pose and matches."""
    out = method.match(f0, f1, pair.K0, pair.K1)
    x0, x1 = _matched_points(f0, f1, out.matches)
    if len(x0):
        correct = symmetric_epipolar_distance(x0, x1, pair.K0, pair.K1, pair.T_0to1) < EPIPOLAR_THRESHOLD
    else:
        correct = np.zeros(0, bool)
    err_R = err_t = math.inf
    if out.R is not None and out.t is not None:
        err_R, err_t = (_finite_or_inf(e) for e in relative_pose_error(pair.T_0to1, out.R, out.t))
    return _record(pair, method.spec.name, f0, f1, out, correct, max(err_R, err_t), out.time_s,
                   error_R=err_R, error_t=err_t)


def score_homography_pair(pair: HomographyPair, method: Method, f0: Features, f1: Features) -> PairRecord:
    """Run `method`, estimate H from its matches, and score H and the matches.

    The time includes the H estimate, so every method pays for the geometry it is judged on.
    """
    out = method.match(f0, f1, None, None)
    x0, x1 = _matched_points(f0, f1, out.matches)
    start = time.perf_counter()
    geometry = estimate_homography(x0, x1)
    time_s = out.time_s + time.perf_counter() - start
    if geometry.flag:
        out.flags.append(f"no_homography:{geometry.flag}")
    # A point sent to infinity by H gives NaN / inf, which never counts as correct.
    with np.errstate(invalid="ignore"):
        correct = np.linalg.norm(warp_points(pair.H, x0) - x1, axis=1) < REPROJECTION_THRESHOLD_PX
    width, height = f0.image_size
    error = corner_error(geometry.H, pair.H, width, height)
    return _record(pair, method.spec.name, f0, f1, out, correct, error, time_s)


# --------------------------------------------------------------------------------------
# Summaries and the report
# --------------------------------------------------------------------------------------


@dataclass
class MethodSummary:
    """One method over one set. auc[k] is the AUC at the set's thresholds[k], in [0, 1]."""

    method: str
    auc: list[float]
    precision: float
    matching_score: float
    mean_blocks: float
    median_time_s: float
    num_pairs: int
    failures: int


@dataclass
class SetReport:
    """All methods on one evaluation set, with the per-pair records."""

    name: str
    path: str
    kind: str  # POSE or HOMOGRAPHY
    thresholds: tuple[float, ...]
    summaries: list[MethodSummary]
    records: list[PairRecord]
    wall_time_s: float

    def summary(self, method: str) -> MethodSummary:
        for s in self.summaries:
            if s.method == method:
                return s
        raise KeyError(method)


@dataclass
class EvalReport:
    """The result of `evaluate`: one SetReport per set, and the settings used."""

    sets: list[SetReport]
    settings: dict[str, Any]
    wall_time_s: float


def summarize(method: str, records: Sequence[PairRecord], thresholds: Sequence[float]) -> MethodSummary:
    """AUC, mean precision and matching score, mean blocks and median time of one method."""
    mine = [r for r in records if r.method == method]
    if not mine:
        return MethodSummary(method, [0.0] * len(thresholds), 0.0, 0.0, 0.0, 0.0, 0, 0)
    return MethodSummary(
        method=method,
        auc=pose_auc([r.error for r in mine], thresholds),
        precision=float(np.mean([r.precision for r in mine])),
        matching_score=float(np.mean([r.matching_score for r in mine])),
        mean_blocks=float(np.mean([r.blocks for r in mine])),
        median_time_s=float(np.median([r.time_s for r in mine])),
        num_pairs=len(mine),
        failures=sum(r.failed for r in mine),
    )


# --------------------------------------------------------------------------------------
# Running an evaluation
# --------------------------------------------------------------------------------------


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


def _check_matcher_options(options: dict[str, Any]) -> None:
    unknown = sorted(set(options) - _LEARNED_OPTIONS)
    if unknown:
        raise ImpError(f"unknown matcher option(s): {', '.join(unknown)}")


def build_methods(
    specs: Sequence[MethodSpec],
    features: str,
    max_keypoints: int,
    resize: int | None,
    device: str,
    weights: PathLike | None,
    model: IMP | None,
    matcher_options: dict[str, Any],
) -> list[Method]:
    """A Matcher per learned method (options: the shared ones, then the method's own)."""
    shared = dict(features=features, max_keypoints=max_keypoints, resize=resize, device=device)
    baseline_options = MatcherOptions(**shared, **matcher_options)
    methods: list[Method] = []
    for spec in specs:
        if spec.learned:
            options = {**matcher_options, **spec.options}
            matcher = Matcher(mode=spec.base, weights=weights, model=model, **shared, **options)
            methods.append(LearnedMethod(spec, matcher))
        else:
            methods.append(BaselineMethod(spec, baseline_options, device))
    return methods


def feature_extractor(
    methods: Sequence[Method], features: str, max_keypoints: int, resize: int | None, device: str
) -> Callable[[Path], Features]:
    """The extraction every method shares: a Matcher's own when there is one.

    Baselines alone need no matcher weights, so they get the same extractor built the way
    the Matcher builds it.
    """
    for method in methods:
        if isinstance(method, LearnedMethod):
            return method.matcher.extract
    extractor = get_extractor(features, max_keypoints=max_keypoints, device=str(resolve_device(device)))
    return lambda path: extractor.extract(load_image(path, resize=resize))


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
    _check_matcher_options(matcher_options)
    runners = build_methods(specs, features, max_keypoints, resize, device, weights, model, matcher_options)
    extract = feature_extractor(runners, features, max_keypoints, resize, device)
    sets = [evaluate_set(d, runners, extract, progress) for d in dirs]
    settings = {
        "impcli": __version__,
        "features": features,
        "max_keypoints": max_keypoints,
        "resize": resize,
        "device": device,
        "weights": _weights_label(runners),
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
