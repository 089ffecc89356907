"""Training: keypoint sampling, losses, and a resumable trainer on a tiny synthetic cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from impcli.datasets.cache import build_cache, load_cache
from impcli.geometry.epipolar import essential_from_pose, fundamental_from_essential
from impcli.models.imp import IMPConfig, load_model
from impcli.models.sinkhorn import log_optimal_transport
from impcli.training.losses import LossWeights, assignment_nll, pose_consistency
from impcli.training.sampling import sample_keypoints
from impcli.training.trainer import TrainConfig, Trainer, learning_rate


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory, texture_dir):
    root = tmp_path_factory.mktemp("cache")
    textures = texture_dir
    build_cache(root / "train", 0, 4, texture_dir=textures, shard_size=2, progress=False, max_keypoints=384)
    build_cache(root / "val", 1_000_000, 2, texture_dir=textures, shard_size=2, progress=False, max_keypoints=384)
    return root


def fake_pair(n0=300, n1=280, matches=120, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    gt = np.stack([rng.permutation(n0)[:matches], rng.permutation(n1)[:matches]], 1)
    un0 = np.ones(n0, bool)
    un0[gt[:, 0]] = False
    un1 = np.ones(n1, bool)
    un1[gt[:, 1]] = False
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    return {
        "keypoints0": rng.uniform(0, 600, (n0, 2)).astype(np.float32),
        "keypoints1": rng.uniform(0, 600, (n1, 2)).astype(np.float32),
        "scores0": rng.random(n0).astype(np.float32), "scores1": rng.random(n1).astype(np.float32),
        "descriptors0": rng.random((n0, 128)).astype(np.float32),
        "descriptors1": rng.random((n1, 128)).astype(np.float32),
        "unmatched0": un0, "unmatched1": un1, "matches": gt,
        "image_size0": np.array([640, 480]), "image_size1": np.array([640, 480]),
        "K0": K, "K1": K, "R": np.eye(3), "t": np.array([1.0, 0.0, 0.0]),
    }


def test_sampling_keeps_ground_truth_consistent() -> None:
    pair = fake_pair()
    rng = np.random.default_rng(0)
    counts = []
    for _ in range(20):
        s = sample_keypoints(pair, 200, rng)
        assert s["keypoints0"].shape == (200, 2) and s["keypoints1"].shape == (200, 2)
        gt = s["gt_matches"]
        counts.append(len(gt))
        # A sampled GT match joins the same original keypoints as before sampling.
        orig0 = {tuple(p) for p in pair["keypoints0"][pair["matches"][:, 0]]}
        assert all(tuple(p) in orig0 for p in s["keypoints0"][gt[:, 0]])
        lookup = {tuple(a): tuple(b) for a, b in zip(pair["keypoints0"][pair["matches"][:, 0]],
                                                     pair["keypoints1"][pair["matches"][:, 1]])}
        for i, j in gt:
            assert lookup[tuple(s["keypoints0"][i])] == tuple(s["keypoints1"][j])
        assert not s["unmatched0"][gt[:, 0]].any() and not s["unmatched1"][gt[:, 1]].any()
    assert min(counts) >= 32 and max(counts) <= 120 and len(set(counts)) > 5  # varied inlier counts
    assert sample_keypoints(pair, 400, rng) is None  # more than the pair has


def test_sampling_all_keypoints_keeps_every_match() -> None:
    pair = fake_pair(n0=200, n1=200, matches=150)
    s = sample_keypoints(pair, 200, np.random.default_rng(1))
    assert len(s["gt_matches"]) == 150


def test_assignment_loss_prefers_the_right_assignment() -> None:
    gt = torch.tensor([[0, 0], [1, 1]])
    un0 = torch.tensor([False, False, True])
    un1 = torch.tensor([False, False, True])
    good = torch.full((3, 3), -5.0)
    good[0, 0] = good[1, 1] = 5.0
    bad = torch.full((3, 3), -5.0)
    bad[0, 1] = bad[1, 0] = 5.0
    dustbin = torch.tensor(0.0)
    l_good = assignment_nll(log_optimal_transport(good[None], dustbin, 50)[0], gt, un0, un1)
    l_bad = assignment_nll(log_optimal_transport(bad[None], dustbin, 50)[0], gt, un0, un1)
    assert l_good < l_bad


def test_pose_consistency_is_small_for_correct_matches_and_has_gradients() -> None:
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-2, 2, (60, 2)), rng.uniform(4, 8, 60)]
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R = np.eye(3)
    t = np.array([0.5, 0.1, 0.0])
    x0 = (X / X[:, 2:]) @ K.T
    X1 = X @ R.T + t
    x1 = (X1 / X1[:, 2:]) @ K.T
    F_gt = torch.tensor(fundamental_from_essential(essential_from_pose(R, t), K, K), dtype=torch.float64)
    k0, k1 = torch.tensor(x0[:, :2]), torch.tensor(x1[:, :2])
    scores = torch.full((1, 60, 60), -10.0, dtype=torch.float64)
    scores[0, torch.arange(60), torch.arange(60)] = 10.0
    scores.requires_grad_(True)
    log_p = log_optimal_transport(scores, torch.tensor(0.0, dtype=torch.float64), 20)[0]
    gt = torch.stack([torch.arange(60), torch.arange(60)], 1)
    l_pose, l_epi = pose_consistency(log_p, k0, k1, gt, F_gt, threshold=0.2, max_px=10.0)
    assert l_pose.item() < 1e-3 and l_epi.item() < 1e-3
    (l_pose + l_epi).backward()
    assert scores.grad is not None and torch.isfinite(scores.grad).all()

    # Shuffled partners: the same terms become large.
    wrong = torch.full((1, 60, 60), -10.0, dtype=torch.float64)
    wrong[0, torch.arange(60), torch.roll(torch.arange(60), 7)] = 10.0
    log_w = log_optimal_transport(wrong, torch.tensor(0.0, dtype=torch.float64), 20)[0]
    w_pose, w_epi = pose_consistency(log_w, k0, k1, gt, F_gt, threshold=0.2, max_px=10.0)
    assert float(w_epi) > 0.3


def test_learning_rate_schedule() -> None:
    cfg = TrainConfig(train_dir="x", out_dir="y", steps=1000, lr=1e-3, warmup_steps=100, decay_start=0.5)
    assert learning_rate(cfg, 0) == pytest.approx(1e-5)
    assert learning_rate(cfg, 300) == pytest.approx(1e-3)
    assert learning_rate(cfg, 999) == pytest.approx(1e-4, rel=0.01)


def small_config(root, out, steps) -> TrainConfig:
    return TrainConfig(
        train_dir=str(root / "train"), val_dir=str(root / "val"), out_dir=str(out), steps=steps, batch_size=1,
        num_keypoints=128, min_keypoints=64, checkpoint_every=2, val_every=2, val_pairs=2, threads=1,
        warmup_steps=1, model=IMPConfig(num_blocks=2), loss=LossWeights(use_pose=True),
    )


def test_trainer_resumes_exactly(tiny_cache, tmp_path) -> None:
    pairs, val = load_cache(tiny_cache / "train"), load_cache(tiny_cache / "val")
    straight = Trainer(small_config(tiny_cache, tmp_path / "a", 4), pairs, val, log=lambda s: None)
    straight.run()

    first = Trainer(small_config(tiny_cache, tmp_path / "b", 2), pairs, val, log=lambda s: None)
    first.run()
    resumed = Trainer(small_config(tiny_cache, tmp_path / "b", 4), pairs, val, log=lambda s: None)
    assert resumed.step == 2
    resumed.run()
    for (k, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), k

    model = load_model(tmp_path / "b" / "model.pt")
    assert model.config.num_blocks == 2
    records = [json.loads(line) for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    vals = [r["val"] for r in records if "val" in r]
    assert vals and len(vals[-1]["precision"]) == 2 and len(vals[-1]["recall"]) == 2
    # Training changed the network.
    assert any(not torch.equal(p, q) for p, q in zip(model.state_dict().values(),
                                                       Trainer(small_config(tiny_cache, tmp_path / "c", 1), pairs)
                                                       .model.state_dict().values()))


def test_imp_train_command_trains_and_resumes(tiny_cache, tmp_path) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    args = ["train", "--data", str(tiny_cache / "train"), "--val", str(tiny_cache / "val"), "--out",
            str(tmp_path / "run"), "--steps", "2", "--batch-size", "1", "--keypoints", "128", "--blocks", "2",
            "--threads", "1", "--val-every", "2"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "model.pt").exists() and (tmp_path / "run" / "checkpoint.pt").exists()
    again = CliRunner().invoke(cli, args[:-6] + ["--steps", "3"] + args[-6:])
    assert again.exit_code == 0 and "resumed from" in again.output


def test_imp_train_refuses_a_cache_of_other_features(tiny_cache, tmp_path) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    result = CliRunner().invoke(cli, ["train", "--data", str(tiny_cache / "train"), "--out", str(tmp_path / "r"),
                                      "--features", "superpoint", "--steps", "1"])
    assert result.exit_code == 1
    assert "rootsift features, not superpoint" in result.output and "Traceback" not in result.output


def test_imp_train_out_of_memory_is_one_line_with_advice(tiny_cache, tmp_path, monkeypatch) -> None:
    from click.testing import CliRunner

    import impcli.training.run as run_module
    from impcli.cli.main import cli

    def exhausted(*args, **kwargs):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    monkeypatch.setattr(run_module, "run_training", exhausted)
    result = CliRunner().invoke(cli, ["train", "--data", str(tiny_cache / "train"), "--out", str(tmp_path / "r"),
                                      "--batch-size", "16", "--keypoints", "1024", "--steps", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "out of memory on cpu at --batch-size 16 --keypoints 1024: lower either" in result.output


def test_trainer_fine_tunes_from_weights(tiny_cache, tmp_path) -> None:
    pairs = load_cache(tiny_cache / "train")
    base = Trainer(small_config(tiny_cache, tmp_path / "base", 1), pairs, log=lambda s: None)
    base.run()
    start = load_model(tmp_path / "base" / "model.pt")

    # The network comes from the file, whatever the config asked for.
    cfg = small_config(tiny_cache, tmp_path / "ft", 0)
    cfg.model = IMPConfig(num_blocks=5)
    cfg.init_weights = str(tmp_path / "base" / "model.pt")
    tuned = Trainer(cfg, pairs, log=lambda s: None)
    assert tuned.cfg.model.num_blocks == 2
    for (k, a), (_, b) in zip(start.state_dict().items(), tuned.model.state_dict().items()):
        assert torch.equal(a, b), k

    tuned.cfg.steps = 1
    tuned.run()
    assert load_model(tmp_path / "ft" / "model.pt").config.num_blocks == 2
    # The exported weights name the run's folders relative to the run, never as absolute paths.
    from impcli.models.imp import load_weights

    recorded = load_weights(tmp_path / "ft" / "model.pt")[1]["train_config"]
    assert recorded["out_dir"] == "ft"
    assert recorded["init_weights"] == "../base/model.pt"
    run = tmp_path / "ft"
    assert (run / recorded["val_dir"]).resolve() == Path(cfg.val_dir).resolve()
    assert (run / recorded["train_dir"]).resolve() == Path(cfg.train_dir).resolve()
    assert any(not torch.equal(p, q) for p, q in zip(start.state_dict().values(), tuned.model.state_dict().values()))


def test_fine_tuning_from_a_corrupt_file_is_one_clear_error(tiny_cache, tmp_path) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    result = CliRunner().invoke(cli, ["train", "--data", str(tiny_cache / "train"), "--out", str(tmp_path / "r"),
                                      "--init", str(bad), "--steps", "1", "--threads", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "cannot read matcher weights" in result.output


def test_imp_train_fine_tunes_on_several_caches(tiny_cache, tmp_path) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    Trainer(small_config(tiny_cache, tmp_path / "base", 1), load_cache(tiny_cache / "train"), log=lambda s: None).run()
    result = CliRunner().invoke(cli, ["train", "--data", str(tiny_cache / "train"), "--data", str(tiny_cache / "val"),
                                      "--out", str(tmp_path / "run"), "--steps", "1", "--batch-size", "1",
                                      "--keypoints", "128", "--threads", "1", "--init", str(tmp_path / "base" / "model.pt"),
                                      "--lr", "1e-4", "--warmup", "5", "--decay-start", "0.5"])
    assert result.exit_code == 0, result.output
    assert "starting from" in result.output
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert saved["train_dir"] == [str(tiny_cache / "train"), str(tiny_cache / "val")]
    assert saved["warmup_steps"] == 5 and saved["decay_start"] == 0.5 and saved["model"]["num_blocks"] == 2


def test_grouping_by_size_keeps_batches_as_large_as_their_first_pair(tmp_path) -> None:
    # Half the pairs are small: without grouping, most batches of 4 are cut to 150 keypoints.
    pairs = [fake_pair(n0=150 if i % 2 else 400, n1=150 if i % 2 else 400, matches=60, seed=i) for i in range(40)]
    sizes = {}
    for grouped in (False, True):
        cfg = TrainConfig(train_dir="unused", out_dir=str(tmp_path / str(grouped)), batch_size=4, num_keypoints=300,
                          threads=1, model=IMPConfig(num_blocks=1), group_by_size=grouped)
        trainer = Trainer(cfg, pairs, log=lambda s: None)
        rng = np.random.default_rng(0)
        sizes[grouped] = [trainer._batch(pairs, rng)["keypoints0"].shape[1] for _ in range(40)]
    assert set(sizes[True]) <= {150, 300} and set(sizes[False]) <= {150, 300}
    # A batch whose first pair is large stays at the cap (300); without grouping few do.
    assert sizes[True].count(300) >= 15 and sizes[False].count(300) <= 6


def test_held_out_validation_scores_blocks_at_the_matchers_threshold(tiny_cache, random_weights) -> None:
    from impcli.training.validate import validate

    val = str(tiny_cache / "val")
    base = validate(str(random_weights), val, num_pairs=5, threads=1).sets[0]
    summary = base.summaries[0]
    assert summary.num_pairs == 2  # the cache has 2 pairs
    assert len(summary.precision_per_block) == len(summary.recall_per_block) == 3
    auc = summary.auc
    assert 0.0 <= auc[0] <= auc[1] <= auc[2] <= 1.0

    # A stricter threshold reaches the per-block metrics too: fewer ground-truth matches found.
    strict = validate(str(random_weights), val, num_pairs=2, threads=1, match_threshold=0.9).sets[0].summaries[0]
    assert sum(strict.recall_per_block) < sum(summary.recall_per_block)

    # No probability exceeds 1: no matches, no pose, every pair a failure; skipped metrics are absent.
    none = validate(str(random_weights), val, num_pairs=2, threads=1, blocks=False, match_threshold=1.0).sets[0]
    assert none.summaries[0].precision_per_block is None and none.summaries[0].recall_per_block is None
    assert none.summaries[0].failures == 2 and none.summaries[0].auc == [0.0, 0.0, 0.0]


def _imp(argv: list[str]):
    from click.testing import CliRunner

    from impcli.cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in argv], catch_exceptions=False)


def test_held_out_validation_command_reports_bad_input_in_one_line(tiny_cache, random_weights, tmp_path) -> None:
    val = str(tiny_cache / "val")
    cases = [
        ([str(tmp_path / "missing.pt"), "--val", val], "matcher weights not found"),
        ([str(random_weights), "--val", str(tmp_path / "empty")], "no cache shards"),
        ([str(random_weights), "--val", val, "--option", "flavour=red"], "unknown matcher option flavour"),
        ([str(random_weights), "--val", val, "--option", "early_stop=red"], "early_stop must be true or false"),
        ([str(random_weights), "--val", val, "--option", "mode=fast"], "unknown mode 'fast'"),
        ([str(random_weights), "--val", val, "--pairs", "0"], "at least 1"),
    ]
    for argv, message in cases:
        result = _imp(["validate", *argv])
        assert result.exit_code == 1, argv
        assert result.stdout == "" and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr


def test_validation_reports_compare_pair_by_pair(tiny_cache, random_weights, tmp_path) -> None:
    val = str(tiny_cache / "val")
    reports = [tmp_path / "a.json", tmp_path / "b.json"]
    for path in reports:
        result = _imp(["validate", random_weights, "--val", val, "--no-blocks", "--threads", "1", "--json", path])
        assert result.exit_code == 0, result.output
        assert "val: 2 pose pairs" in result.stdout and "per block" not in result.stdout
    # The report imp eval writes: one set (the cache, by its resolved path), one method, every pair.
    written = json.loads(reports[0].read_text())
    (one_set,) = written["sets"]
    assert one_set["path"] == str((tiny_cache / "val").resolve()) and one_set["thresholds"] == [5.0, 10.0, 20.0]
    assert [(r["name0"], r["method"]) for r in one_set["pairs"]] == [("seed1000000/0", "imp"), ("seed1000001/0", "imp")]
    assert all(r["error"] is None or r["error"] >= 0 for r in one_set["pairs"])
    assert "precision_per_block" not in one_set["methods"][0]

    # The same weights twice: no gap on any threshold.
    result = _imp(["compare", *reports])
    assert result.exit_code == 0
    assert "2 pairs" in result.stdout and result.stdout.count("a - b = +0.0  [+0.0, +0.0]") == 3

    # With blocks, the console shows them and the report carries them.
    result = _imp(["validate", random_weights, "--val", val, "--threads", "1", "--json", tmp_path / "c.json"])
    assert result.exit_code == 0 and "per block  precision" in result.stdout
    assert len(json.loads((tmp_path / "c.json").read_text())["sets"][0]["methods"][0]["recall_per_block"]) == 3


def test_training_that_renders_pairs_asks_for_textures(tmp_path) -> None:
    result = _imp(["train", "--data", tmp_path / "train", "--out", tmp_path / "run", "--generate", "2"])
    assert result.exit_code == 1 and "--textures DIR" in result.stderr and result.stderr.count("\n") == 1


def test_held_out_validation_scores_a_nearest_neighbour_baseline_on_the_caches_pairs(tiny_cache, random_weights,
                                                                                    tmp_path) -> None:
    """`--baseline mnn` scores plain mutual NN of the cache's own features, pair for pair the
    pairs a weight file is scored on, so `imp compare` can set the two side by side."""
    from impcli.datasets.cache import load_cache
    from impcli.geometry.pose import angle_error_rotation, angle_error_translation
    from impcli.models.nearest_neighbor import mutual_nn
    from impcli.pipeline.geometry import estimate_pose, ransac_threshold_px
    from impcli.pipeline.options import MatcherOptions
    from impcli.training.validate import validate

    val = str(tiny_cache / "val")
    defaults = MatcherOptions()
    report = validate(None, val, num_pairs=5, threads=1, baseline="mnn").sets[0]
    (summary,) = report.summaries
    assert summary.method == "mnn" and summary.num_pairs == 2 and summary.precision_per_block is None
    # The same pose, computed here from the cache: mutual NN, the Matcher's estimator, the true K.
    for pair, record in zip(load_cache(val), report.records):
        matches, _ = mutual_nn(pair["descriptors0"], pair["descriptors1"])
        size0, size1 = tuple(pair["image_size0"]), tuple(pair["image_size1"])
        threshold = ransac_threshold_px(size0, size1, defaults.ransac_threshold)
        estimate = estimate_pose(pair["keypoints0"][matches[:, 0]], pair["keypoints1"][matches[:, 1]], size0, size1,
                                 pair["K0"], pair["K1"], threshold, defaults.ransac_confidence,
                                 refine=defaults.refine_pose).geometry
        expected = max(angle_error_rotation(estimate.R, pair["R"]), angle_error_translation(estimate.t, pair["t"]))
        assert record.method == "mnn" and record.num_matches == len(matches)
        assert record.error == pytest.approx(expected, abs=1e-6)

    # The ratio test is another method with its own matches.
    ratio = validate(None, val, num_pairs=5, threads=1, baseline="nnrt:ratio=0.7").sets[0].summaries[0]
    assert ratio.method == "nnrt:ratio=0.7" and ratio.matching_score != summary.matching_score

    # The command line: a report beside a weight file's, compared pair by pair.
    learned, plain = tmp_path / "imp.json", tmp_path / "mnn.json"
    assert _imp(["validate", random_weights, "--val", val, "--no-blocks", "--threads", "1", "--json", learned]).exit_code == 0
    result = _imp(["validate", "--baseline", "mnn", "--val", val, "--threads", "1", "--json", plain])
    assert result.exit_code == 0 and "mnn" in result.stdout and "per block" not in result.stdout
    result = _imp(["compare", learned, plain, "--methods", "imp,mnn"])
    assert result.exit_code == 0 and "2 pairs" in result.stdout


def test_held_out_validation_wants_weights_or_a_baseline(tiny_cache, random_weights) -> None:
    val = str(tiny_cache / "val")
    cases = [
        (["--val", val], "give matcher weights or --baseline"),
        ([str(random_weights), "--val", val, "--baseline", "mnn"], "give matcher weights or --baseline"),
        (["--val", val, "--baseline", "eimp"], "--baseline takes mnn or nnrt"),
        (["--val", val, "--baseline", "nnrt:colour=red"], "unknown option(s) colour"),
        (["--val", val, "--baseline", "mnn", "--option", "mode=eimp"], "unknown matcher option(s): mode"),
    ]
    for argv, message in cases:
        result = _imp(["validate", *argv])
        assert result.exit_code == 1, argv
        assert result.stdout == "" and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
