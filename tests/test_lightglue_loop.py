"""LightGlue's network under IMP's procedure (`pipeline/iterative.run_loop`), the `network` option,
and LightGlue's own procedure as an `imp eval` baseline.

The features are the reference fixture's (tests/data/lightglue_reference.npz: the example pair's
ALIKED keypoints and descriptors), so no extraction runs where none is needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from impcli import ImpError
from impcli.cli.main import cli
from impcli.features.base import Features
from impcli.models.imp import IMP, IMPConfig
from impcli.models.lightglue import load_lightglue
from impcli.pipeline import iterative
from impcli.pipeline.matcher import Matcher
from impcli.pipeline.options import MatcherOptions

DATA = Path(__file__).parent / "data"
WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "lightglue_aliked.pt"


@pytest.fixture(scope="module")
def pair() -> tuple[Features, Features, dict]:
    ref = dict(np.load(DATA / "lightglue_reference.npz"))
    feats = [Features(ref[f"keypoints{i}"], np.ones(len(ref[f"keypoints{i}"]), np.float32),
                      ref[f"descriptors{i}"].astype(np.float32), tuple(int(v) for v in ref[f"size{i}"]))
             for i in (0, 1)]
    return feats[0], feats[1], ref


@pytest.fixture(scope="module")
def network():
    return load_lightglue(WEIGHTS)[0]


def _pairs(matches) -> set[tuple[int, int]]:
    return set(map(tuple, np.asarray(matches).reshape(-1, 2).tolist()))


def test_the_loop_runs_lightglue_as_its_reference_does_when_every_stage_is_off(pair, network):
    """All 9 layers, no stop, no pooling, no pose-guided matching: the loop's matches are LightGlue's."""
    f0, f1, ref = pair
    opts = MatcherOptions(features="aliked", network="lightglue", early_stop=False, pose_guided=False, threads=1)
    outcome = iterative.run_loop(network, f0, f1, opts)
    assert len([e for e in outcome.iterations if getattr(e, "block", None)]) == 9
    assert _pairs(outcome.matches) == _pairs(ref["matches"])


def test_the_procedure_stops_early_pools_and_guides_lightglue(pair, network):
    """IMP stops on pose convergence; EIMP prunes keypoints (features and their rotary encodings
    together, or the next layer could not run) and ends on fewer of them."""
    f0, f1, _ = pair
    imp = Matcher(MatcherOptions(features="aliked", network="lightglue", mode="imp", threads=1), model=network)
    eimp = Matcher(MatcherOptions(features="aliked", network="lightglue", mode="eimp", threads=1), model=network)
    r_imp, r_eimp = imp.match_features(f0, f1), eimp.match_features(f0, f1)
    for result in (r_imp, r_eimp):
        assert 3 <= result.blocks_run < 9  # early stop, from the first pose block on
        assert len(result.matches) > 500 and result.F is not None
        assert result.iterations[-1].to_dict()["stage"] == "pose_guided"
    last = r_eimp.blocks[-1]
    assert last.keypoints0 < len(f0) and last.keypoints1 < len(f1)
    assert r_imp.blocks[-1].keypoints0 == len(f0)
    # The matches are the Matcher's after pose-guided matching: about the same set for both.
    overlap = len(_pairs(r_imp.matches) & _pairs(r_eimp.matches))
    assert overlap > 0.8 * min(len(r_imp.matches), len(r_eimp.matches))


def test_pose_guided_matching_masks_lightglue_without_sinkhorn(pair, network, monkeypatch):
    """guided_renormalize is Sinkhorn's: on LightGlue's dual softmax it is not run, whatever its value."""
    f0, f1, _ = pair
    base = dict(features="aliked", network="lightglue", threads=1, num_blocks=4)
    plain = iterative.run_loop(network, f0, f1, MatcherOptions(**base, guided_renormalize=0))
    asked = iterative.run_loop(network, f0, f1, MatcherOptions(**base, guided_renormalize=10))
    assert _pairs(plain.matches) == _pairs(asked.matches)
    calls = []
    original = iterative.sinkhorn
    monkeypatch.setattr(iterative, "sinkhorn", lambda *a, **k: calls.append(1) or original(*a, **k))
    assert iterative.run_loop(network, f0, f1, MatcherOptions(**base, guided_renormalize=10)).iterations[-1].to_dict()[
        "stage"] == "pose_guided"
    assert calls == []


def test_the_network_option_is_checked_and_recorded(pair, network):
    # The default is recorded as None, as stores made before the option (without the key) read it.
    assert MatcherOptions().to_dict()["network"] is None and MatcherOptions().network_used == "imp"
    with pytest.raises(ImpError, match="unknown network"):
        MatcherOptions(network="superglue")
    with pytest.raises(ImpError, match="not the lightglue network"):
        Matcher(MatcherOptions(features="aliked", network="lightglue", threads=1), model=IMP(IMPConfig()))
    with pytest.raises(ImpError, match="lightglue_rootsift.pt"):
        Matcher(MatcherOptions(features="rootsift", network="lightglue", threads=1))
    matcher = Matcher(features="aliked", network="lightglue", threads=1, num_blocks=3)
    assert matcher.weights_path.name == "lightglue_aliked.pt"
    f0, f1, _ = pair
    config = matcher.match_features(f0, f1).config
    assert config["network_used"] == "lightglue" and config["model"]["network"] == "lightglue"
    assert config["weights"].endswith("lightglue_aliked.pt")


def test_imp_match_takes_the_network_option(tmp_path, herzjesu):
    out = tmp_path / "res.json"
    result = CliRunner().invoke(cli, ["match", *map(str, herzjesu), "--features", "aliked", "--network", "lightglue",
                                      "--max-keypoints", "256", "--threads", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    saved = json.loads(out.read_text())
    assert saved["config"]["network"] == "lightglue" and len(saved["matches"]) > 50
    bad = CliRunner().invoke(cli, ["match", *map(str, herzjesu), "--network", "superglue"])
    assert bad.exit_code != 0 and "superglue" in bad.output


def test_eval_runs_lightglue_own_procedure_beside_ours(tmp_path):
    """One command: LightGlue's own procedure and LightGlue under IMP, the same features and scoring."""
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(cli, ["eval", str(DATA / "pairs_with_gt.txt"), "--features", "aliked",
                                      "--methods", "lightglue,lightglue:depth_confidence=-1,imp:network=lightglue,mnn",
                                      "--max-keypoints", "256", "--threads", "1", "--quiet", "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    networks = report["settings"]["networks"]
    assert set(networks) == {"lightglue", "lightglue:depth_confidence=-1", "imp:network=lightglue"}
    assert all(n["network"] == "lightglue" and n["weights"].endswith("lightglue_aliked.pt") for n in networks.values())
    blocks = {s["method"]: s["mean_blocks"] for s in report["sets"][0]["methods"]}
    assert blocks["lightglue:depth_confidence=-1"] == 9 and blocks["mnn"] == 0
    assert 1 <= blocks["lightglue"] <= 9
    bad = CliRunner().invoke(cli, ["eval", str(DATA / "pairs_with_gt.txt"), "--methods", "lightglue:ratio=0.8"])
    assert bad.exit_code != 0 and "unknown option" in bad.output


def test_bench_times_lightglue_own_procedure_beside_ours(herzjesu):
    """`imp bench --features aliked --modes lightglue,lg-imp`: both on the same keypoints, one table."""
    from impcli.evaluation.benchmark import run_benchmark

    report = run_benchmark(*herzjesu, [128], ["lightglue", "lightglue-all", "lg-imp"], runs=1, threads=1,
                           extractors=[], features="aliked")
    rows = {row.mode: row for row in report.rows}
    assert set(rows) == {"lightglue", "lightglue-all", "lg-imp"}
    assert rows["lightglue-all"].blocks == 9 and rows["lightglue-all"].kept_last_block == (128, 128)
    assert rows["lightglue"].blocks < 9 and rows["lg-imp"].blocks < 9
    assert all(row.matches > 20 and row.median_s > 0 for row in rows.values())
    with pytest.raises(ImpError, match="unknown benchmark modes"):
        run_benchmark(*herzjesu, [128], ["superglue"], runs=1, extractors=[], features="aliked")
