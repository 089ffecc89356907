"""Held-out validation of trained weights on a cache: matching per block and pose accuracy.

    imp validate WEIGHTS.pt --val CACHE_DIR [--pairs 200] [--json REPORT.json]
    imp validate --baseline mnn --val CACHE_DIR        (a nearest-neighbour baseline, same pairs)

The result is the report `imp eval` writes (:class:`~impcli.evaluation.scoring.EvalReport`),
with one set (the cache) and one method, scored by the same code: the pose error and AUC of
:mod:`impcli.evaluation.scoring`, so two weight files compare pair by pair with `imp compare`.

Per block: precision and recall of the mutual matches against the depth ground truth
(all keypoints of each pair, up to the cache's count), at the match threshold the matcher
uses; they travel in the method's summary. Pose: the full test-time procedure
(Matcher.match_features with the true intrinsics), AUC of the max(R, t) error at 5/10/20 deg;
a pair without a pose counts as an infinite error.

A baseline (`mnn`, `nnrt`, `nnrt:ratio=0.9`, as in `imp eval --methods`) is scored on the same
pairs of the cache's own features, with the Matcher's robust estimator: the question "does the
learned matcher beat plain nearest neighbours on these held-out pairs?" is then one `imp compare`.
It has no blocks, so no per-block metrics.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__

from ..devices import set_threads
from ..errors import ImpError
from ..evaluation.scoring import EvalReport

#: progress(pairs done, pairs in all)
ProgressCallback = Callable[[int, int], None]

#: A pair with fewer keypoints than this in either view is not matched: a failure.
MIN_KEYPOINTS = 16


def pair_names(seed: int) -> tuple[str, str]:
    """The names a cache pair goes by in a report: its seed identifies it within its cache."""
    return f"seed{seed}/0", f"seed{seed}/1"


def _baseline_method(spec: str, val_dir: str, options: dict[str, Any]):
    """A nearest-neighbour baseline on the cache's features; options go to its robust estimator."""
    from ..evaluation.methods import BaselineMethod, check_matcher_options, parse_method
    from ..pipeline.options import MatcherOptions
    from .run import cache_features

    method = parse_method(spec)
    if method.learned:
        raise ImpError(f"--baseline takes mnn or nnrt (with options, e.g. nnrt:ratio=0.9), not {spec!r}; "
                       "give weights to score a learned matcher")
    check_matcher_options(options)
    return BaselineMethod(method, MatcherOptions(**{**options, "features": cache_features(val_dir)}), "cpu")


def _learned_method(weights: str, val_dir: str, options: dict[str, Any]):
    """IMP / EIMP with `weights`, built for the features and extractor file the cache records."""
    from ..evaluation.methods import LearnedMethod, MethodSpec
    from ..models.imp import load_model
    from ..pipeline.matcher import Matcher
    from .run import cache_settings

    model = load_model(weights)
    # The cache holds features of the type the weights were trained for (checked by the
    # caller), made by the extractor file it records; the matcher is built for the same.
    options.setdefault("features", model.config.features)
    built = cache_settings(val_dir)
    recorded = built.get("extractor_weights")
    if recorded and options["features"] == built.get("extractor") and Path(recorded).is_file():
        options.setdefault("feature_weights", recorded)
    matcher = Matcher(model=model, resize=None, **options)
    mode = matcher.options.mode
    return LearnedMethod(MethodSpec(mode, mode, {k: v for k, v in options.items() if k != "mode"}), matcher)


def validate(weights: str | None, val_dir: str, num_pairs: int = 200, threads: int | None = None,
             blocks: bool = True, progress: ProgressCallback | None = None, baseline: str | None = None,
             **options: Any) -> EvalReport:
    """Score `weights` (or the nearest-neighbour `baseline`) on the first `num_pairs` pairs of the
    cache `val_dir`; options go to the Matcher (for a baseline, to its robust estimator)."""
    from ..evaluation.pairs import POSE, PosePair
    from ..evaluation.scoring import POSE_THRESHOLDS_DEG, SetReport, score_pose_pair, summarize, unscored_record
    from ..features.base import Features
    from .run import open_cache
    from .sampling import collate, sample_keypoints
    from .trainer import block_precision_recall

    start = time.perf_counter()
    if num_pairs < 1:
        raise ImpError("the number of validation pairs must be at least 1")
    if (weights is None) == (baseline is None):
        raise ImpError("give matcher weights or --baseline (mnn, nnrt), not both or neither")
    if threads:
        set_threads(threads)
    torch.set_flush_denormal(True)
    if baseline is not None:
        method = _baseline_method(baseline, val_dir, options)
        features, blocks = method.options.features, False
    else:
        assert weights is not None  # exactly one of weights, baseline (checked above)
        method = _learned_method(weights, val_dir, options)
        model = method.matcher.model
        features = model.config.features
        # Block metrics at the threshold the matcher applies, so that an option changes both.
        theta_m = method.matcher.options.theta_m(model.config.match_threshold)
    name = method.spec.name
    # The cache must hold the features the weights were trained for (a clear error otherwise).
    pairs = open_cache(val_dir, features)
    rng = np.random.default_rng(0)
    correct = predicted = total = 0
    records = []
    n = min(num_pairs, len(pairs))
    if progress:
        progress(0, n)
    for i in range(n):
        pair = pairs[i]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = pair["R"], pair["t"]
        gt = PosePair(*pair_names(int(pair["seed"])), pair["K0"], pair["K1"], T, line=i + 1)
        f0 = Features(pair["keypoints0"], pair["scores0"], pair["descriptors0"], tuple(pair["image_size0"]))
        f1 = Features(pair["keypoints1"], pair["scores1"], pair["descriptors1"], tuple(pair["image_size1"]))
        size = min(len(f0), len(f1))
        if size < MIN_KEYPOINTS:
            records.append(unscored_record(gt, name, f0, f1))
        else:
            sample = sample_keypoints(pair, size, rng, min_matches=0, max_matches=size) if blocks else None
            if sample is not None:
                batch = collate([sample])
                with torch.no_grad():
                    c, p, t = block_precision_recall(model(batch), batch, theta_m)
                correct, predicted, total = correct + c, predicted + p, total + t
            records.append(score_pose_pair(gt, method, f0, f1))
        if progress:
            progress(i + 1, n)
    summary = summarize(name, records, POSE_THRESHOLDS_DEG)
    if blocks:
        summary.precision_per_block = (np.asarray(correct) / np.maximum(predicted, 1)).round(4).tolist()
        summary.recall_per_block = (np.asarray(correct) / np.maximum(total, 1)).round(4).tolist()
    root = Path(val_dir).resolve()
    wall = time.perf_counter() - start
    # The set's path is the resolved cache folder: caches reuse seed ranges, so only the
    # folder tells two caches' "seed42" apart when reports are compared.
    report_set = SetReport(name=root.name, path=str(root), kind=POSE, thresholds=POSE_THRESHOLDS_DEG,
                           summaries=[summary], records=records, wall_time_s=wall)
    settings = {"impcli": __version__, "weights": None if weights is None else str(weights), "baseline": baseline,
                "validation_pairs": n, "blocks": blocks, "matcher_options": dict(options)}
    return EvalReport(sets=[report_set], settings=settings, wall_time_s=wall)
