"""Scoring one method on one pair, and summarising a method over a set: the evaluation protocol.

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
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..features.base import Features
from ..geometry.epipolar import symmetric_epipolar_distance
from ..geometry.homography import corner_error, warp_points
from ..geometry.metrics import pose_auc
from ..geometry.pose import relative_pose_error
from ..robust import estimate_homography
from .methods import Method, Outcome
from .pairs import HomographyPair, Pair, PosePair

POSE_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
HOMOGRAPHY_THRESHOLDS_PX = (3.0, 5.0, 10.0)
#: SuperGlue's threshold on the symmetric epipolar error (normalised coordinates).
EPIPOLAR_THRESHOLD = 5e-4
#: A homography match is correct within this many pixels of its true position in image 1.
REPROJECTION_THRESHOLD_PX = 3.0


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


def unscored_record(pair: Pair, method: str, f0: Features, f1: Features) -> PairRecord:
    """A pair the method was not run on (too few keypoints to match): a failure, never skipped."""
    out = Outcome(np.zeros((0, 2), np.int64), None, None, 0, 0.0, ["few_keypoints"])
    extra = {"error_R": math.inf, "error_t": math.inf} if isinstance(pair, PosePair) else {}
    return _record(pair, method, f0, f1, out, np.zeros(0, bool), math.inf, 0.0, **extra)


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


@dataclass
class MethodSummary:
    """One method over one set. auc[k] is the AUC at the set's thresholds[k], in [0, 1].

    precision_per_block / recall_per_block: the network's mutual matches after each block
    against ground-truth matches, where the set has them (held-out synthetic validation,
    ``training.validate``); None otherwise.
    """

    method: str
    auc: list[float]
    precision: float
    matching_score: float
    mean_blocks: float
    median_time_s: float
    num_pairs: int
    failures: int
    precision_per_block: list[float] | None = None
    recall_per_block: list[float] | None = None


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
