"""imp bench: the report's structure (speed itself is measured, never asserted)."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from impcli.cli.main import cli
from impcli.evaluation.benchmark import PeakMemory, run_benchmark, top_n
from impcli.features.base import Features


def test_top_n_keeps_the_strongest() -> None:
    f = Features(np.arange(10, dtype=np.float32).reshape(5, 2), np.array([0.1, 0.9, 0.5, 0.7, 0.2], np.float32),
                 np.eye(5, dtype=np.float32), (10, 10))
    sub = top_n(f, 3)
    assert np.allclose(sorted(sub.scores), [0.5, 0.7, 0.9])


def test_peak_memory_sees_an_allocation() -> None:
    with PeakMemory() as m:
        block = np.ones(64 * 2**20 // 8)  # 64 MB
        block.sum()
    assert m.peak > 64 * 2**20


def test_benchmark_rows_and_ratios(herzjesu, random_weights) -> None:
    report = run_benchmark(*herzjesu, keypoints=[128, 100000], modes=["imp-all", "eimp"], runs=1, threads=1,
                           weights=random_weights)
    assert [(r.mode, r.keypoints) for r in report.rows] == [("imp-all", 128), ("eimp", 128)]  # 100000: too many
    assert report.ratio("imp-all", 128) == 1.0 and report.ratio("eimp", 128) > 0
    assert all(r.peak_rss_gb > 0 and r.blocks >= 1 for r in report.rows)
    json.dumps(report.to_dict())


def test_bench_command_writes_json(herzjesu, random_weights, tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs",
                                      "1", "--threads", "1", "--weights", str(random_weights), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["rows"][0]["keypoints"] == 64
    bad = CliRunner().invoke(cli, ["bench", "--keypoints", "many", "--weights", str(random_weights)])
    assert bad.exit_code == 1 and "comma-separated integers" in bad.output
