"""imp finetune: the image split, the mix of caches, the verdict, and a tiny run end to end.

The end-to-end run reconstructs the five fountain views of tests/data with a small random
network (labelling itself is tested in test_sfm_labels.py), trains two steps and validates:
what it proves is the plumbing (weights written and loadable, the report's before / after,
resuming, refusals), not that fine-tuning helps.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from impcli import ImpError
from impcli.training.finetune import (
    FinetuneConfig,
    MixedPairs,
    ModeComparison,
    PairRef,
    finetune,
    split_pairs,
    verdict,
)

FOUNTAIN = Path(__file__).parent / "data" / "sfm_fountain" / "images"
#: Small enough for seconds: 256 keypoints at the images' own 480 px, two training steps.
TINY = dict(max_keypoints=256, resize=0, threads=1, steps=2, batch_size=2, num_keypoints=128, min_shared=20,
            min_train_pairs=1, min_heldout_pairs=1)


def _complete(scene: str, n: int) -> list[PairRef]:
    names = [f"{scene}_{i:02d}.jpg" for i in range(n)]
    return [PairRef(scene, k, a, b) for k, (a, b) in enumerate((a, b) for i, a in enumerate(names) for b in names[i + 1:])]


def _images(pairs: list[PairRef]) -> set[tuple[str, str]]:
    return {(p.scene, n) for p in pairs for n in (p.name0, p.name1)}


def test_no_held_out_pair_shares_an_image_with_a_training_pair() -> None:
    chain = [PairRef("drone", k, f"d{i:02d}", f"d{j:02d}") for k, (i, j) in
             enumerate((i, j) for i in range(12) for j in (i + 1, i + 2) if j < 12)]
    pairs = _complete("facade", 10) + chain + _complete("tiny", 3)
    split = split_pairs(pairs, holdout=0.3, seed=1)
    assert not _images(split.train) & _images(split.heldout)
    for p in split.heldout:
        assert {p.name0, p.name1} <= set(split.heldout_images[p.scene])
    assert len(split.train) + len(split.heldout) + split.dropped == len(pairs)
    assert len(split.heldout_images["facade"]) == 3 and len(split.heldout_images["drone"]) == 4
    assert split.heldout_images["tiny"] == []  # three images: nothing to hold out, all trained on
    # The held-out part of a sequence is connected: its images give pairs, not isolated views.
    assert sum(p.scene == "drone" for p in split.heldout) >= 4
    again = split_pairs(pairs, holdout=0.3, seed=1)
    assert again.heldout_images == split.heldout_images and again.train == split.train


def test_mixed_pairs_draw_each_source_at_its_share() -> None:
    mixed = MixedPairs([{"src": "photo"}] * 3, [{"src": "synthetic"}] * 1000, fraction=0.25)
    rng = np.random.default_rng(0)
    draws = [mixed[int(rng.integers(len(mixed)))]["src"] for _ in range(4000)]
    assert abs(draws.count("synthetic") / len(draws) - 0.25) < 0.03
    with pytest.raises(ImpError):
        MixedPairs([], [{}], 0.5)


def _comparison(mode: str, change: float, low: float, high: float) -> ModeComparison:
    return ModeComparison(mode, {}, {}, change, (low, high), 0.5)


def test_the_verdict_claims_no_more_than_the_pairs_show() -> None:
    assert verdict([_comparison("imp", 0.02, 0.01, 0.03), _comparison("eimp", 0.01, 0.001, 0.02)], 40) == ("better", True)
    assert verdict([_comparison("imp", 0.02, -0.01, 0.05)], 40) == ("better", False)
    assert verdict([_comparison("imp", 0.02, 0.01, 0.03)], 3) == ("better", False)  # too few pairs to be sure
    assert verdict([_comparison("imp", -0.02, -0.03, -0.01)], 40) == ("worse", True)
    assert verdict([_comparison("imp", 0.02, 0.0, 0.1), _comparison("eimp", -0.01, -0.1, 0.0)], 40)[0] == "mixed"
    assert verdict([_comparison("imp", 0.0, 0.0, 0.0)], 40) == ("unchanged", False)


def test_the_command_line_defaults_are_the_library_defaults() -> None:
    from impcli.cli.finetune import DEFAULTS

    library = {f.name: f.default for f in fields(FinetuneConfig)}
    assert {k: library[k] for k in DEFAULTS} == DEFAULTS


def test_bad_settings_are_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ImpError, match="held-out fraction"):
        FinetuneConfig(holdout=1.0)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ImpError, match="no images"):
        finetune(empty, tmp_path / "w.pt")
    (tmp_path / "w.pt").write_bytes(b"")
    with pytest.raises(ImpError, match="exists; give --force"):
        finetune(FOUNTAIN, tmp_path / "w.pt")
    foreign = tmp_path / "aliked_cache"
    foreign.mkdir()
    (foreign / "cache.json").write_text(json.dumps({"extractor": "aliked"}))
    with pytest.raises(ImpError, match="holds aliked features, not rootsift"):
        finetune(FOUNTAIN, tmp_path / "v.pt", data=[str(foreign)])
    assert not (tmp_path / "v.finetune").exists()  # refused before any work


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory, random_weights: Path):
    pytest.importorskip("pycolmap", reason='SfM labelling needs pycolmap: pip install -e ".[colmap]"')
    root = tmp_path_factory.mktemp("finetune")
    photos = root / "fountain"
    shutil.copytree(FOUNTAIN, photos)
    lines: list[str] = []
    report = finetune(photos, root / "out" / "mine.pt", work=root / "work", init=str(random_weights), holdout=0.4,
                      log=lines.append, **TINY)
    return root, photos, report, lines


def test_a_tiny_run_writes_loadable_weights_and_a_before_after_report(tiny_run, random_weights: Path) -> None:
    from impcli.models.imp import load_weights
    from impcli.pipeline.matcher import Matcher

    root, photos, report, lines = tiny_run
    out = root / "out" / "mine.pt"
    model, meta = load_weights(out)
    assert model.config.features == "rootsift" and meta["step"] == 2
    # Provenance relative to the weights' folder: no absolute path of the machine travels.
    assert (out.parent / meta["finetune"]["init"]).resolve() == random_weights.resolve()
    assert (out.parent / meta["finetune"]["photos"][0]).resolve() == photos.resolve()
    assert not any(Path(p).is_absolute() for p in [meta["finetune"]["init"], meta["finetune"]["report"],
                                                  *meta["finetune"]["photos"], meta["train_config"]["out_dir"]])
    result = Matcher(weights=str(out), max_keypoints=128, resize=None, threads=1).match(
        photos / "0003.jpg", photos / "0004.jpg")
    assert result.num_matches > 0

    saved = json.loads((root / "out" / "mine.json").read_text())
    assert saved["verdict"] == report.verdict in ("better", "worse", "mixed", "unchanged")
    assert [m["mode"] for m in saved["modes"]] == ["imp", "eimp"]
    for m in saved["modes"]:
        for side in ("before", "after"):
            assert set(m[side]["auc"]) == {"5", "10", "20"} and len(m[side]["precision_per_block"]) == 3
    (scene,) = saved["scenes"]
    assert scene["scene"] == "fountain" and scene["registered"] >= 4
    split = saved["split"]
    held = set(split["heldout_images"]["fountain"])
    assert len(held) == 2 and split["heldout_pairs"] >= 1 and split["train_pairs"] >= 1
    assert all(set(p[1:]) <= held for p in split["heldout"])
    assert not any(set(p[1:]) & held for p in split["train"])
    # The validation reports are imp eval's format, their pairs named by folder and image.
    before = json.loads(Path(saved["reports"]["before_eimp"]).read_text())
    assert before["sets"][0]["pairs"][0]["name0"].startswith("fountain/")
    assert any(line.startswith("split: ") for line in lines) and any("step 2/2" in line for line in lines)


def test_the_command_reuses_the_reconstruction_resumes_and_refuses_overwrites(tiny_run, random_weights: Path) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    root, photos, _, _ = tiny_run
    args = ["finetune", str(photos), "--out", str(root / "cli" / "w.pt"), "--work", str(root / "work"),
            "--init", str(random_weights), "--holdout", "0.4", "--modes", "eimp", "--max-keypoints", "256",
            "--resize", "0", "--threads", "1", "--steps", "1", "--batch-size", "2", "--keypoints", "128",
            "--min-shared", "20", "--min-train-pairs", "1", "--min-heldout-pairs", "1",
            # Any cache of the same features mixes in: the first run's training pairs stand in for synthetic ones.
            "--data", str(root / "out" / "mine.finetune" / "split" / "train"), "--quiet"]
    runner = CliRunner()
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "held-out pairs: " in result.output and "fine-tuned" in result.output
    assert "written to" in result.output.splitlines()[-1]
    assert (root / "cli" / "w.pt").is_file() and (root / "cli" / "w.json").is_file()
    training = json.loads((root / "cli" / "w.json").read_text())["training"]
    assert training["data_fraction"] == 0.5 and len(training["data"]) == 1
    # Options off by default stay out of the record, so runs made before them still resume.
    assert "colour" not in json.loads((root / "cli" / "w.finetune" / "finetune.json").read_text())

    again = runner.invoke(cli, args)
    assert again.exit_code == 1 and "exists; give --force" in again.output
    changed = runner.invoke(cli, [*args, "--force", "--lr", "0.001"])
    assert changed.exit_code == 1 and "other settings (lr: 5e-05, now 0.001)" in changed.output
    more = runner.invoke(cli, [*args[:-1], "--force", "--steps", "2"])  # more steps continue the run
    assert more.exit_code == 0, more.output
    assert "resumed from" in more.output and json.loads((root / "cli" / "w.json").read_text())["training"]["resumed_at"] == 1
    # A run that resumes must train on the pairs it started with (here: the record of them differs).
    split = root / "cli" / "w.finetune" / "split.json"
    split.write_text(split.read_text().replace('"dropped_pairs": ', '"dropped_pairs": 1'))
    moved = runner.invoke(cli, [*args, "--force"])
    assert moved.exit_code == 1 and "the labelled pairs changed" in moved.output


def test_too_few_pairs_say_how_many_were_labelled_and_what_is_needed(tiny_run, random_weights: Path) -> None:
    root, photos, _, _ = tiny_run
    settings = {**TINY, "min_heldout_pairs": 3}
    with pytest.raises(ImpError, match=r"\d+ pairs labelled among \d registered images; holding out 2 images .* "
                                       r"needs at least 3 held-out and 1 training pairs"):
        finetune(photos, root / "few" / "w.pt", work=root / "work", init=str(random_weights), **settings)
