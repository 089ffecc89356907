"""Is one method really better than another on the same pairs? A paired bootstrap of the AUC gap.

    imp compare eval.json --set strecha_wide --methods eimp,nnrt
    imp compare old.json new.json --set strecha_wide --methods imp
    imp compare learned.json baselines.json --set rgbd --methods eimp,nnrt
    imp compare val_a.json val_b.json
    imp compare a_default.json b_default.json a_wide.json b_wide.json

Every report is the one ``imp eval --json`` writes (``imp validate --json`` writes the same,
with one set, the cache, and one method). The first form compares two methods of one report,
the second one method across two reports (two weight files on the same pairs), the third a
method of one report with a method of another. Reports come two by two (a1 b1 a2 b2 ...,
one set each): with several sets the gap is that of the mean of the per-set AUCs, the
statistic of a selection rule over several sets. A report with one set needs no --set, a set
with one method no --methods.

On a few dozen pairs one pair moves AUC@10 by several points, so a gap between two methods
means little without its spread. The pairs are resampled with replacement, the same draw for
both methods, so what the two share (hard pairs are hard for both) cancels in the difference.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ImpError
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


@dataclass(frozen=True)
class _Side:
    """One method on one set of one report: its per-pair errors by (name0, name1)."""

    label: str
    set_path: str | None
    errors: dict[tuple[str, str], float]
    thresholds: list[float]


def _read(path: str) -> dict:
    try:
        report = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ImpError(f"report not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ImpError(f"cannot read the report {path}: {exc}") from None
    if not isinstance(report, dict) or not isinstance(report.get("sets"), list):
        raise ImpError(f"{path} is not an imp eval or validate report")
    return report


def _choose_set(report: dict, path: str, set_name: str | None) -> dict:
    sets = {s["name"]: s for s in report["sets"]}
    if set_name is None:
        if len(sets) != 1:
            raise ImpError(f"{path} holds {len(sets)} sets; give --set")
        return next(iter(sets.values()))
    if set_name not in sets:
        raise ImpError(f"no set {set_name!r} in the report; it has {', '.join(sets) or 'none'}")
    return sets[set_name]


def _side(report: dict, path: str, set_name: str | None, method: str | None, label: str | None = None) -> _Side:
    """The errors of `method` on the chosen set of `report` (the set's only method if None)."""
    chosen = _choose_set(report, path, set_name)
    known = sorted({r["method"] for r in chosen["pairs"]})
    if method is None:
        if len(known) != 1:
            raise ImpError(f"{path} holds {len(known)} methods on {chosen['name']}; give --methods")
        method = known[0]
    errors = {(r["name0"], r["name1"]): _error(r["error"]) for r in chosen["pairs"] if r["method"] == method}
    if not errors:
        raise ImpError(f"no method {method!r} on {chosen['name']}; the report has {', '.join(known) or 'none'}")
    return _Side(label or f"{method} ({path})", chosen.get("path"), errors, [float(t) for t in chosen["thresholds"]])


def _aligned(a: _Side, b: _Side) -> tuple[list[float], list[float]]:
    if a.errors.keys() != b.errors.keys():
        only_a, only_b = len(a.errors.keys() - b.errors.keys()), len(b.errors.keys() - a.errors.keys())
        raise ImpError(f"the two sides do not cover the same pairs ({only_a} only in the first, "
                       f"{only_b} only in the second)")
    keys = sorted(a.errors)
    return [a.errors[k] for k in keys], [b.errors[k] for k in keys]


def _two_by_two(reports: list[dict], paths: Sequence[str], set_name: str | None,
                methods: Sequence[str]) -> list[tuple[_Side, _Side]]:
    """Reports a1 b1 a2 b2 ...: method A (or M, or the only one) of a_k against B of b_k."""
    if len(reports) % 2:
        raise ImpError("reports come two by two (a b, or a1 b1 a2 b2 ... one set each)")
    if len(methods) > 2:
        raise ImpError("--methods takes M (in both) or A,B (A from the first, B from the second)")
    names = (list(methods) * 2)[:2] if methods else [None, None]
    groups = []
    for k in range(0, len(reports), 2):
        a = _side(reports[k], paths[k], set_name, names[0])
        b = _side(reports[k + 1], paths[k + 1], set_name, names[1])
        if a.set_path is not None and b.set_path is not None and a.set_path != b.set_path:
            # Validation caches reuse seed ranges, so pair names alone could pair different scenes.
            raise ImpError(f"the reports score different sets: {a.set_path} and {b.set_path}")
        groups.append((a, b))
    sets = [a.set_path for a, _ in groups if a.set_path is not None]
    if len(set(sets)) < len(sets):
        raise ImpError("each two reports must score a different set (a set counted twice weighs double)")
    return groups


def compare_reports(paths: Sequence[str], set_name: str | None = None, methods: Sequence[str] = (),
                    **bootstrap) -> tuple[str, str, int, list[PairedDifference]]:
    """The command's work: (label a, label b, number of pairs, differences).

    Several sets (reports two by two): the gap in the mean of the per-set AUCs.
    """
    if not paths:
        raise ImpError("give one report (two methods) or reports two by two")
    reports = [_read(p) for p in paths]
    try:
        if len(reports) == 1:
            if len(methods) != 2:
                raise ImpError("one report needs --methods A,B")
            groups = [(_side(reports[0], paths[0], set_name, methods[0], label=methods[0]),
                       _side(reports[0], paths[0], set_name, methods[1], label=methods[1]))]
        else:
            groups = _two_by_two(reports, paths, set_name, methods)
    except (KeyError, TypeError, ValueError):
        raise ImpError("a report is incomplete (write it with imp eval --json or imp validate --json)") from None
    thresholds = groups[0][0].thresholds
    if any(side.thresholds != thresholds for group in groups for side in group):
        raise ImpError("the reports use different AUC thresholds")
    diffs = paired_mean_auc_difference([_aligned(a, b) for a, b in groups], thresholds, **bootstrap)
    if len(groups) == 1:
        label_a, label_b = groups[0][0].label, groups[0][1].label
    else:
        label_a, label_b = ", ".join(paths[0::2]), ", ".join(paths[1::2])
    return label_a, label_b, sum(len(a.errors) for a, _ in groups), diffs
