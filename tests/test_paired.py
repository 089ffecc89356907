"""Paired bootstrap of an AUC gap: the point estimate, its interval, and the command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from click.testing import CliRunner

from impcli import ImpError
from impcli.cli.main import cli
from impcli.evaluation.paired import paired_auc_difference, paired_mean_auc_difference


def compare(argv: list[str]):
    """`imp compare ARGV`: the result, with .exit_code, .stdout and .stderr."""
    return CliRunner().invoke(cli, ["compare", *argv], catch_exceptions=False)


def test_the_gap_on_the_given_pairs_is_computed_by_hand() -> None:
    # AUC@5 of errors (1, 3): area 0.25 + 1.5 + 2 over 5 = 0.75; of (fail, 3): 0.75 + 1 over 5 = 0.35.
    (d,) = paired_auc_difference([1.0, 3.0], [math.inf, 3.0], [5.0], num_resamples=200)
    assert d.threshold == 5.0 and d.difference == pytest.approx(0.40)
    assert d.low <= d.difference <= d.high


def test_identical_errors_give_no_gap_and_no_spread() -> None:
    errors = np.random.default_rng(1).uniform(0, 30, 40)
    for d in paired_auc_difference(errors, errors, [5, 10, 20], num_resamples=300):
        assert d.difference == d.low == d.high == 0.0 and d.prob_a_better == 0.0


def test_a_method_better_on_every_pair_wins_every_resample() -> None:
    b = np.random.default_rng(2).uniform(1, 9, 30)
    d5, d10 = paired_auc_difference(b - 0.5, b, [5, 10], num_resamples=500)
    assert d5.difference > 0 and d10.difference > 0 and d10.low > 0 and d10.prob_a_better == 1.0
    # The two sides share each draw, so a small gap on every pair comes out sharp.
    assert d10.high - d10.low < 0.05


def test_the_interval_widens_with_fewer_pairs_and_reproduces_with_its_seed() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 12, 200), rng.uniform(0, 12, 200)
    few = paired_auc_difference(a[:20], b[:20], [10], num_resamples=1000)[0]
    many = paired_auc_difference(a, b, [10], num_resamples=1000)[0]
    assert (many.high - many.low) < (few.high - few.low)
    assert paired_auc_difference(a, b, [10], seed=7) == paired_auc_difference(a, b, [10], seed=7)


def test_bad_arguments_raise_impcli_errors() -> None:
    with pytest.raises(ImpError, match="same pairs"):
        paired_auc_difference([1.0, 2.0], [1.0], [10])
    with pytest.raises(ImpError, match="no pairs"):
        paired_auc_difference([], [], [10])
    with pytest.raises(ImpError, match="between 0 and 1"):
        paired_auc_difference([1.0], [2.0], [10], level=95)


def _eval_report(errors: dict[str, list], name: str = "wide", path: str | None = None) -> dict:
    """The shape `imp eval --json` (and `imp validate --json`) writes, one set of pairs p0, p1, ...;
    null is a failure."""
    pairs = [{"name0": f"p{i}", "name1": f"q{i}", "method": m, "error": e, "failed": e is None}
             for m, errs in errors.items() for i, e in enumerate(errs)]
    one_set = {"name": name, "kind": "pose", "thresholds": [5.0, 10.0, 20.0], "methods": [], "pairs": pairs}
    if path is not None:
        one_set["path"] = path
    return {"sets": [one_set]}


def test_the_command_compares_two_methods_of_one_report(tmp_path) -> None:
    path = tmp_path / "eval.json"
    path.write_text(json.dumps(_eval_report({"imp": [1.0, 3.0], "nnrt": [None, 3.0]})))
    result = compare([str(path), "--set", "wide", "--methods", "imp,nnrt", "--resamples", "100"])
    assert result.exit_code == 0
    out = result.stdout
    assert "wide, 2 pairs: a = imp, b = nnrt" in out
    assert "AUC@5: a - b = +40.0" in out  # the hand-computed case above


def test_the_command_compares_one_method_across_two_reports(tmp_path) -> None:
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps(_eval_report({"imp": [4.0, 2.0, None]})))
    new.write_text(json.dumps(_eval_report({"imp": [4.0, 2.0, None]})))
    result = compare([str(old), str(new), "--set", "wide", "--methods", "imp"])
    assert result.exit_code == 0
    assert "AUC@10: a - b = +0.0  [+0.0, +0.0]" in result.stdout


def test_the_command_reports_bad_input_in_one_line(tmp_path) -> None:
    good = tmp_path / "eval.json"
    good.write_text(json.dumps(_eval_report({"imp": [1.0, 2.0], "nnrt": [2.0, 3.0]})))
    short = tmp_path / "short.json"
    short.write_text(json.dumps(_eval_report({"imp": [1.0]})))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    val_a, val_b = tmp_path / "val_a.json", tmp_path / "val_b.json"
    val_a.write_text(json.dumps(_eval_report({"imp": [1.0]}, name="val", path="/cache/wide/val")))
    val_b.write_text(json.dumps(_eval_report({"imp": [2.0]}, name="val", path="/cache/shift/val")))
    two_sets = tmp_path / "two_sets.json"
    report = _eval_report({"imp": [1.0, 2.0], "nnrt": [2.0, 3.0]})
    report["sets"].append(dict(report["sets"][0], name="dark"))
    two_sets.write_text(json.dumps(report))
    cases = [
        ([str(tmp_path / "missing.json"), "--set", "wide", "--methods", "imp,nnrt"], "report not found"),
        ([str(broken), "--set", "wide", "--methods", "imp,nnrt"], "cannot read the report"),
        ([str(good), "--set", "dark", "--methods", "imp,nnrt"], "no set 'dark'"),
        ([str(good), "--set", "wide", "--methods", "imp,mnn"], "no method 'mnn'"),
        ([str(good), "--set", "wide"], "needs --methods A,B"),
        ([str(two_sets), "--methods", "imp,nnrt"], "give --set"),
        ([str(good), str(good), "--set", "wide"], "2 methods on wide; give --methods"),
        ([str(good), str(short), "--set", "wide", "--methods", "imp"], "same pairs (1 only in the first"),
        ([str(listed), str(listed)], "not an imp eval or validate report"),
        ([str(val_a), str(val_b)], "different sets"),  # the same seeds, different scenes
        ([str(good), str(good), str(val_a)], "two by two"),
    ]
    for argv, message in cases:
        result = compare(argv)
        assert result.exit_code == 1, argv
        assert result.stdout == "" and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr


def test_the_gap_over_several_sets_is_the_gap_of_the_mean_of_their_aucs() -> None:
    # Set 1: the hand-computed case above (+0.40 at AUC@5); set 2: the same errors on both sides (0).
    (d,) = paired_mean_auc_difference([([1.0, 3.0], [math.inf, 3.0]), ([2.0, 4.0, 6.0], [2.0, 4.0, 6.0])], [5.0],
                                      num_resamples=300)
    assert d.difference == pytest.approx(0.20)
    # Set 2 adds no spread: the largest resampled gap is set 1 drawing its first pair twice
    # (AUC@5 0.9 against 0), halved by the mean over the two sets.
    assert d.low <= d.difference <= d.high <= 0.45 + 1e-12
    # One set is the one-set bootstrap, draw for draw.
    rng = np.random.default_rng(4)
    a, b = rng.uniform(0, 12, 50), rng.uniform(0, 12, 50)
    assert paired_mean_auc_difference([(a, b)], [10], seed=3) == paired_auc_difference(a, b, [10], seed=3)
    with pytest.raises(ImpError, match="no sets"):
        paired_mean_auc_difference([], [10])


def _validation_report(cache: str, errors: list) -> dict:
    """What `imp validate --json` writes: one set (the cache, by its resolved path), one method."""
    return _eval_report({"imp": errors}, name=cache.rsplit("/", 1)[-1], path=cache)


def test_the_command_reads_validation_reports_two_by_two(tmp_path) -> None:
    reports = {
        "a_wide": _validation_report("/cache/wide", [1.0, 3.0]), "b_wide": _validation_report("/cache/wide", [None, 3.0]),
        "a_shift": _validation_report("/cache/shift", [2.0, 4.0]), "b_shift": _validation_report("/cache/shift", [2.0, 4.0]),
    }
    for name, report in reports.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(report))
    paths = [str(tmp_path / f"{n}.json") for n in ("a_wide", "b_wide", "a_shift", "b_shift")]
    result = compare(paths + ["--resamples", "100"])
    assert result.exit_code == 0
    out = result.stdout
    assert out.startswith("mean over 2 sets, 4 pairs: a = ") and "AUC@5: a - b = +20.0" in out
    # An odd count, or one set twice, is refused in one line.
    for argv, message in [(paths[:3], "two by two"), (paths[:2] * 2, "a different set")]:
        result = compare(argv)
        assert result.exit_code == 1
        err = result.stderr
        assert err.count("\n") == 1 and message in err, err
