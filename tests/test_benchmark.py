"""imp bench: the report's structure (speed itself is measured, never asserted)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from impcli.cli.main import cli
from impcli import ImpError
from impcli.evaluation.benchmark import PeakMemory, load_extractors, run_benchmark, time_extraction, top_n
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
                           weights=random_weights, extractors=[])
    assert [(r.mode, r.keypoints) for r in report.rows] == [("imp-all", 128), ("eimp", 128)]  # 100000: too many
    assert report.ratio("imp-all", 128) == 1.0 and report.ratio("eimp", 128) > 0
    assert all(r.peak_rss_gb > 0 and r.blocks >= 1 for r in report.rows)
    json.dumps(report.to_dict())


def test_bench_command_writes_json(herzjesu, random_weights, tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs",
                                      "1", "--threads", "1", "--weights", str(random_weights), "--extractors", "none",
                                      "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["rows"][0]["keypoints"] == 64
    bad = CliRunner().invoke(cli, ["bench", "--keypoints", "many", "--weights", str(random_weights)])
    assert bad.exit_code == 1 and "comma-separated integers" in bad.output


@pytest.fixture()
def random_aliked_env(tmp_path, monkeypatch):
    """$IMPCLI_ALIKED_WEIGHTS naming a random aliked-t16 network; no SuperPoint weights anywhere."""
    import torch

    from impcli.features.aliked import MODELS, ALIKEDNet

    torch.manual_seed(0)
    path = tmp_path / "aliked-t16.pth"
    torch.save(ALIKEDNet(MODELS["aliked-t16"]).state_dict(), path)
    monkeypatch.setenv("IMPCLI_ALIKED_WEIGHTS", str(path))
    monkeypatch.delenv("IMPCLI_SUPERPOINT_WEIGHTS", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return path


def test_extraction_is_timed_per_feature_type(herzjesu, random_aliked_env) -> None:
    extractors, skipped = load_extractors(None, max_keypoints=100)
    assert list(extractors) == ["rootsift", "aliked"]
    assert list(skipped) == ["superpoint"] and "superpoint_v1.pth not found" in skipped["superpoint"]
    rows = time_extraction(*herzjesu, extractors, resize=256, runs=2)
    assert [r.features for r in rows] == ["rootsift", "aliked"]
    for row in rows:
        assert row.image_size == (256, 171) and row.max_keypoints == 100 and 0 < row.keypoints <= 100
        assert len(row.runs_s) == 4 and row.median_s > 0  # 2 runs x 2 images
    # A type asked for by name must be available, and an unknown one is refused.
    with pytest.raises(ImpError, match="superpoint_v1.pth"):
        load_extractors(["superpoint"])
    with pytest.raises(ImpError, match="unknown feature type"):
        load_extractors(["sift-ish"])


def test_bench_command_reports_extraction(herzjesu, random_weights, random_aliked_env, tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs",
                                      "1", "--threads", "1", "--weights", str(random_weights), "--extract-resize",
                                      "256", "--extract-keypoints", "100", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "feature extraction per image" in result.stdout and "aliked" in result.stdout
    assert "superpoint extraction: not timed" in result.stdout
    report = json.loads(out.read_text())
    assert [row["features"] for row in report["extraction"]] == ["rootsift", "aliked"]
    assert list(report["extraction_skipped"]) == ["superpoint"]
    only = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs", "1",
                                    "--weights", str(random_weights), "--extractors", "rootsift",
                                    "--extract-resize", "256", "--json", str(out)])
    assert only.exit_code == 0, only.output
    assert [row["features"] for row in json.loads(out.read_text())["extraction"]] == ["rootsift"]
    unknown = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--weights", str(random_weights),
                                       "--extractors", "sift-ish"])
    assert unknown.exit_code == 1 and "unknown feature type" in unknown.output and "kpts" not in unknown.output
