"""Is one method really better than another on the same pairs? A paired bootstrap of the AUC gap.

    python -m impcli.evaluation.paired eval.json --set strecha_wide --methods eimp,nnrt
    python -m impcli.evaluation.paired old.json new.json --set strecha_wide --methods imp
    python -m impcli.evaluation.paired learned.json baselines.json --set rgbd --methods eimp,nnrt
    python -m impcli.evaluation.paired val_a.json val_b.json
    python -m impcli.evaluation.paired a_default.json b_default.json a_wide.json b_wide.json

The first form compares two methods of one ``imp eval --json`` report, the second one method
across two reports (two weight files on the same pairs), the third a method of one report with
a method of another. The last two read reports of ``python -m impcli.training.validate --json``:
two on one held-out set, or several two by two (a1 b1 a2 b2 ..., one set each), where the gap
is that of the mean of the per-set AUCs, the statistic of a selection rule over several sets.

On a few dozen pairs one pair moves AUC@10 by several points, so a gap between two methods
means little without its spread. The pairs are resampled with replacement, the same draw for
both methods, so what the two share (hard pairs are hard for both) cancels in the difference.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import ImpError
from ..geometry.metrics import pose_auc


@dataclass(frozen=True)
class PairedDifference:
    """AUC(a) - AUC(b) at one threshold, in [-1, 1], with its bootstrap interval."""

    threshold: float
    difference: float  # on the pairs as given
    low: float  # percentile interval of the resampled differences
    high: float
    prob_a_better: float  # fraction of resamples in which a's AUC is strictly higher


def paired_auc_difference(errors_a: Sequence[float], errors_b: Sequence[float], thresholds: Sequence[float],
                          num_resamples: int = 2000, level: float = 0.95, seed: int = 0) -> list[PairedDifference]:
    """Paired percentile bootstrap of the AUC gap; errors_a[i] and errors_b[i] are the same pair.

    Errors as pose_auc takes them (inf or NaN: a failure). Seeded, so a report reproduces.
    """
    return paired_mean_auc_difference([(errors_a, errors_b)], thresholds, num_resamples, level, seed)


def paired_mean_auc_difference(groups: Sequence[tuple[Sequence[float], Sequence[float]]],
                               thresholds: Sequence[float], num_resamples: int = 2000, level: float = 0.95,
                               seed: int = 0) -> list[PairedDifference]:
    """The gap in the MEAN of per-set AUCs over several sets, each set (errors_a, errors_b) paired.

    This is the statistic a selection rule over several held-out sets reads ("mean AUC@10 over
    the four sets"). Pairs are resampled within each set, so every set keeps its size and
    weight, and the same draw serves both sides. One set: ``paired_auc_difference``.
    """
    if not groups:
        raise ImpError("no sets to compare")
    if num_resamples < 1:
        raise ImpError("the number of resamples must be at least 1")
    if not 0.0 < level < 1.0:
        raise ImpError("the interval level must lie between 0 and 1")
    sides = []
    for errors_a, errors_b in groups:
        a = np.asarray(errors_a, dtype=np.float64).ravel()
        b = np.asarray(errors_b, dtype=np.float64).ravel()
        if len(a) != len(b):
            raise ImpError(f"paired errors need the same pairs, got {len(a)} and {len(b)}")
        if len(a) == 0:
            raise ImpError("no pairs to compare")
        sides.append((a, b))
    rng = np.random.default_rng(seed)
    gaps = np.zeros((num_resamples, len(thresholds)))
    for a, b in sides:
        draws = rng.integers(0, len(a), size=(num_resamples, len(a)))
        gaps += np.array([np.subtract(pose_auc(a[i], thresholds), pose_auc(b[i], thresholds)) for i in draws])
    gaps /= len(sides)
    point = np.mean([np.subtract(pose_auc(a, thresholds), pose_auc(b, thresholds)) for a, b in sides], axis=0)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(gaps, [tail, 100.0 - tail], axis=0)
    return [PairedDifference(float(t), float(point[k]), float(low[k]), float(high[k]), float(np.mean(gaps[:, k] > 0)))
            for k, t in enumerate(thresholds)]


# --------------------------------------------------------------------------------------
# Reading the reports
# --------------------------------------------------------------------------------------


def _error(value) -> float:
    """A report's error; null (how the reports write a failure) becomes inf."""
    return math.inf if value is None else float(value)


def eval_errors(report: dict, set_name: str, method: str) -> tuple[dict[tuple[str, str], float], list[float]]:
    """Per-pair errors of `method` on `set_name` in an ``imp eval --json`` report, and its thresholds."""
    sets = {s["name"]: s for s in report["sets"]}
    if set_name not in sets:
        raise ImpError(f"no set {set_name!r} in the report; it has {', '.join(sets) or 'none'}")
    chosen = sets[set_name]
    errors = {(r["name0"], r["name1"]): _error(r["error"]) for r in chosen["pairs"] if r["method"] == method}
    if not errors:
        known = sorted({r["method"] for r in chosen["pairs"]})
        raise ImpError(f"no method {method!r} on {set_name}; the report has {', '.join(known) or 'none'}")
    return errors, [float(t) for t in chosen["thresholds"]]


def validation_errors(report: dict) -> tuple[dict[int, float], list[float]]:
    """Per-pair errors of a ``python -m impcli.training.validate --json`` report by seed, and its thresholds."""
    if "pair_errors" not in report or "thresholds" not in report:
        raise ImpError("the validation report has no per-pair errors (write it with validate --json)")
    return {int(seed): _error(err) for seed, err in report["pair_errors"]}, [float(t) for t in report["thresholds"]]


def _read(path: str) -> dict:
    try:
        report = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ImpError(f"report not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ImpError(f"cannot read the report {path}: {exc}") from None
    if not isinstance(report, dict):
        raise ImpError(f"{path} is not an imp eval or validate report")
    return report


def _aligned(errors_a: dict, errors_b: dict) -> tuple[list[float], list[float]]:
    if errors_a.keys() != errors_b.keys():
        only_a, only_b = len(errors_a.keys() - errors_b.keys()), len(errors_b.keys() - errors_a.keys())
        raise ImpError(f"the two sides do not cover the same pairs ({only_a} only in the first, "
                       f"{only_b} only in the second)")
    keys = sorted(errors_a)
    return [errors_a[k] for k in keys], [errors_b[k] for k in keys]


def _compare_evals(reports: list[dict], paths: Sequence[str], set_name: str | None,
                   methods: Sequence[str]) -> tuple[list[str], list, list[float]]:
    if set_name is None:
        raise ImpError("eval reports need --set")
    if len(reports) == 1 and len(methods) != 2:
        raise ImpError("one eval report needs --methods A,B")
    if len(reports) == 2 and len(methods) not in (1, 2):
        raise ImpError("two eval reports need --methods M (in both) or A,B (A from the first, B from the second)")
    names = list(methods) * (2 // len(methods))
    sides = [(reports[0], names[0]), (reports[-1], names[1])]
    labels = names if len(reports) == 1 else [f"{names[0]} ({paths[0]})", f"{names[1]} ({paths[1]})"]
    try:
        (errors_a, thresholds), (errors_b, _) = (eval_errors(r, set_name, m) for r, m in sides)
    except (KeyError, TypeError, ValueError):
        raise ImpError("an eval report is incomplete (write it with imp eval --json)") from None
    return labels, [_aligned(errors_a, errors_b)], thresholds


def _compare_validations(reports: list[dict], paths: Sequence[str]) -> tuple[list[str], list, list[float]]:
    """Reports two by two (a1 b1 a2 b2 ...), each two on one cache, the caches all different."""
    if len(reports) % 2:
        raise ImpError("validation reports come two by two (a b, or a1 b1 a2 b2 ... one cache each)")
    groups, caches, thresholds = [], [], None
    for k in range(0, len(reports), 2):
        first, second = reports[k], reports[k + 1]
        if first.get("val_dir") != second.get("val_dir"):
            # Caches reuse seeds (each set starts its own range), so seeds alone could pair
            # different scenes.
            raise ImpError(f"the validation reports come from different caches: {first.get('val_dir')} "
                           f"and {second.get('val_dir')}")
        caches.append(first.get("val_dir"))
        try:
            (errors_a, set_thresholds), (errors_b, _) = (validation_errors(r) for r in (first, second))
        except (TypeError, ValueError):
            raise ImpError("a validation report is incomplete (write it with validate --json)") from None
        if thresholds is not None and set_thresholds != thresholds:
            raise ImpError("the validation reports use different AUC thresholds")
        thresholds = set_thresholds
        groups.append(_aligned(errors_a, errors_b))
    if len(set(caches)) < len(caches):
        raise ImpError("each two reports must come from a different cache (a set counted twice weighs double)")
    if len(groups) == 1:
        return list(paths), groups, thresholds
    return [", ".join(paths[0::2]), ", ".join(paths[1::2])], groups, thresholds


def compare_reports(paths: Sequence[str], set_name: str | None = None, methods: Sequence[str] = (),
                    **bootstrap) -> tuple[str, str, int, list[PairedDifference]]:
    """The command's work: (label a, label b, number of pairs, differences).

    Several sets (validation reports two by two): the gap in the mean of the per-set AUCs.
    """
    reports = [_read(p) for p in paths]
    is_eval = ["sets" in r for r in reports]
    if not reports or (all(is_eval) and len(reports) > 2):
        raise ImpError("give one eval report (two methods) or two reports")
    if all(is_eval):
        labels, groups, thresholds = _compare_evals(reports, paths, set_name, methods)
    elif len(reports) >= 2 and not any(is_eval):
        labels, groups, thresholds = _compare_validations(reports, paths)
    else:
        raise ImpError("give one eval report, two eval reports, or validation reports two by two")
    diffs = paired_mean_auc_difference(groups, thresholds, **bootstrap)
    return labels[0], labels[1], sum(len(a) for a, _ in groups), diffs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m impcli.evaluation.paired", description=__doc__.split("\n")[0])
    parser.add_argument("reports", nargs="+", help="one imp eval --json report, two reports, or validation reports two by two")
    parser.add_argument("--set", dest="set_name", help="the set to compare on (eval reports)")
    parser.add_argument("--methods", default="", help="A,B (one eval report, or A from the first of two), or M in both")
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--level", type=float, default=0.95, help="interval level")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        label_a, label_b, n, diffs = compare_reports(args.reports, args.set_name, methods,
                                                     num_resamples=args.resamples, level=args.level, seed=args.seed)
    except ImpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    where = f"{args.set_name}, " if args.set_name else ""
    if len(args.reports) > 2:
        where = f"mean over {len(args.reports) // 2} sets, "
    print(f"{where}{n} pairs: a = {label_a}, b = {label_b}; AUC points, "
          f"{args.resamples} paired resamples, {100 * args.level:g}% interval")
    for d in diffs:
        print(f"AUC@{d.threshold:g}: a - b = {100 * d.difference:+.1f}  [{100 * d.low:+.1f}, {100 * d.high:+.1f}]  "
              f"a better in {100 * d.prob_a_better:.0f}% of resamples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
