"""Held-out synthetic validation of trained weights: matching per block and pose accuracy.

    python -m impcli.training.validate WEIGHTS.pt --val CACHE_DIR [--pairs 200] [--json REPORT.json]

Per block: precision and recall of the mutual matches against the depth ground truth
(all keypoints of each pair, up to the cache's count), at the match threshold the matcher
uses. Pose: the full test-time procedure (Matcher.match_features with the true intrinsics),
AUC of the max(R, t) error at 5/10/20 deg; a pair without a pose counts as an infinite error.
The report also holds each pair's error by seed, so that two weight files can be compared pair
by pair (``python -m impcli.evaluation.paired A.json B.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from .. import ImpError


def validate(weights: str, val_dir: str, num_pairs: int = 200, threads: int | None = None, blocks: bool = True,
             **options) -> dict:
    """Score `weights` on the first `num_pairs` pairs of the cache `val_dir`; options go to Matcher."""
    from ..datasets.cache import load_cache
    from ..evaluation.scoring import POSE_THRESHOLDS_DEG
    from ..features.base import Features
    from ..geometry.metrics import pose_auc
    from ..geometry.pose import angle_error_rotation, angle_error_translation
    from ..models.imp import load_model
    from ..pipeline.matcher import Matcher
    from .sampling import collate, sample_keypoints
    from .trainer import block_precision_recall

    if num_pairs < 1:
        raise ImpError("the number of validation pairs must be at least 1")
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    model = load_model(weights)
    matcher = Matcher(model=model, resize=None, **options)
    # Block metrics at the threshold the matcher applies, so that an option changes both.
    theta_m = matcher.options.theta_m(model.config.match_threshold)
    try:
        pairs = load_cache(val_dir)
    except FileNotFoundError as exc:
        raise ImpError(str(exc)) from None
    rng = np.random.default_rng(0)
    correct = predicted = total = 0
    errors = []
    seeds = []
    n = min(num_pairs, len(pairs))
    for i in range(n):
        pair = pairs[i]
        seeds.append(int(pair["seed"]))
        size = min(len(pair["keypoints0"]), len(pair["keypoints1"]))
        if size < 16:
            errors.append(np.inf)
            continue
        sample = sample_keypoints(pair, size, rng, min_matches=0, max_matches=size)
        if sample is not None and blocks:
            batch = collate([sample])
            with torch.no_grad():
                c, p, t = block_precision_recall(model(batch), batch, theta_m)
            correct, predicted, total = correct + c, predicted + p, total + t
        f0 = Features(pair["keypoints0"], pair["scores0"], pair["descriptors0"], tuple(pair["image_size0"]))
        f1 = Features(pair["keypoints1"], pair["scores1"], pair["descriptors1"], tuple(pair["image_size1"]))
        r = matcher.match_features(f0, f1, pair["K0"], pair["K1"])
        if r.R is None:
            errors.append(np.inf)
        else:
            errors.append(max(angle_error_rotation(r.R, pair["R"]), angle_error_translation(r.t, pair["t"])))
    report: dict = {"pairs": n, "val_dir": str(Path(val_dir).resolve())}
    if blocks:
        report["precision_per_block"] = (np.asarray(correct) / np.maximum(predicted, 1)).round(4).tolist()
        report["recall_per_block"] = (np.asarray(correct) / np.maximum(total, 1)).round(4).tolist()
    report["pose_auc_5_10_20"] = [round(a, 4) for a in pose_auc(errors, POSE_THRESHOLDS_DEG)]
    report["pose_failures"] = int(np.sum(~np.isfinite(errors)))
    # null for a failure: inf is not JSON.
    report["pair_errors"] = [[s, float(e) if np.isfinite(e) else None] for s, e in zip(seeds, errors)]
    report["thresholds"] = list(POSE_THRESHOLDS_DEG)  # of pose_auc_5_10_20, for a paired comparison
    return report


def _parse_option(text: str) -> tuple[str, object]:
    from ..evaluation.methods import parse_value

    key, _, value = text.partition("=")
    return key.strip(), parse_value(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m impcli.training.validate", description=__doc__.split("\n")[0])
    parser.add_argument("weights")
    parser.add_argument("--val", required=True, help="validation cache folder")
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="a Matcher option, e.g. early_stop=false (repeatable)")
    parser.add_argument("--no-blocks", action="store_true", help="skip the per-block precision / recall")
    parser.add_argument("--json", metavar="PATH", help="also write the report with every pair's error here")
    args = parser.parse_args(argv)
    options = dict(_parse_option(o) for o in args.option)
    try:
        report = validate(args.weights, args.val, args.pairs, args.threads, blocks=not args.no_blocks, **options)
        if args.json:
            _write(report, args.json)
    except ImpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in report.items() if k != "pair_errors"}, indent=1))
    return 0


def _write(report: dict, path: str) -> None:
    from ..io.results import write_json_atomic

    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, report)
    except OSError as exc:
        raise ImpError(f"cannot write {path}: {exc.strerror or exc}") from None


if __name__ == "__main__":
    sys.exit(main())
