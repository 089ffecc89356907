"""An evaluation report as tables (one per set) and as JSON."""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any, Union

from rich.console import Console
from rich.table import Table

from ..errors import ImpError
from .pairs import POSE
from .scoring import EvalReport, MethodSummary, PairRecord, SetReport


def _threshold_label(value: float, kind: str) -> str:
    unit = "" if kind == POSE else "px"
    return f"AUC@{value:g}{unit}"


def _percent(value: float) -> str:
    return f"{100.0 * value:.1f}"


def set_table(report: SetReport) -> Table:
    """method | AUC at each threshold | precision | matching score | mean blocks | median time/pair.

    AUC, precision and matching score in percent, as in the SuperGlue paper.
    """
    error = "max(R, t) angle error, degrees" if report.kind == POSE else "mean corner error, px"
    table = Table(title=f"{report.name}: {_pairs_in(report)} {report.kind} pairs (AUC of the {error})")
    table.add_column("method", no_wrap=True)
    for threshold in report.thresholds:
        table.add_column(_threshold_label(threshold, report.kind), justify="right", no_wrap=True)
    for header in ("precision", "matching\nscore", "mean\nblocks", "median\ntime/pair", "failures"):
        table.add_column(header, justify="right", no_wrap=True)
    for s in report.summaries:
        table.add_row(
            s.method,
            *(_percent(a) for a in s.auc),
            _percent(s.precision),
            _percent(s.matching_score),
            f"{s.mean_blocks:.2f}",
            f"{1000.0 * s.median_time_s:.1f} ms",
            f"{s.failures}/{s.num_pairs}",
        )
    return table


def _pairs_in(report: SetReport) -> int:
    return max((s.num_pairs for s in report.summaries), default=0)


def print_report(report: EvalReport, console: Console | None = None) -> None:
    """One table per set."""
    console = console or Console()
    for set_report in report.sets:
        console.print(set_table(set_report))


# --------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------


def _json_number(value: float | None) -> float | None:
    """inf and NaN are not JSON: a failure's error is written as null (see "failed")."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def _record_dict(record: PairRecord) -> dict[str, Any]:
    d = asdict(record)
    for key in ("error", "error_R", "error_t"):
        d[key] = _json_number(d[key])
    d["failed"] = record.failed
    return d


def _summary_dict(summary: MethodSummary, thresholds: tuple[float, ...]) -> dict[str, Any]:
    d = asdict(summary)
    for key in ("precision_per_block", "recall_per_block"):  # only where the set has them
        if d[key] is None:
            del d[key]
    d["auc"] = {f"{t:g}": a for t, a in zip(thresholds, summary.auc)}
    return d


def report_to_dict(report: EvalReport) -> dict[str, Any]:
    """A JSON-ready dictionary: settings, then per set the summaries and per-pair records."""
    return {
        "settings": dict(report.settings),
        "wall_time_s": report.wall_time_s,
        "sets": [
            {
                "name": s.name,
                "path": s.path,
                "kind": s.kind,
                "thresholds": list(s.thresholds),
                "wall_time_s": s.wall_time_s,
                "methods": [_summary_dict(m, s.thresholds) for m in s.summaries],
                "pairs": [_record_dict(r) for r in s.records],
            }
            for s in report.sets
        ],
    }


def write_json(report: EvalReport, path: Union[str, os.PathLike]) -> None:
    """Write the report atomically (temporary file, then rename)."""
    path = Path(path)
    text = json.dumps(report_to_dict(report), indent=2, allow_nan=False)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text + "\n")
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:
        raise ImpError(f"cannot write {path}: {exc.strerror or exc}") from None
