"""impcli.batch from Python, without the CLI: extract, match, run_batch, stores, progress."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import FAST_OPTIONS
from impcli import ImpError, Matcher
from impcli.batch import (
    BatchCounts,
    FeatureStore,
    MatchStore,
    as_entries,
    extract,
    match,
    run_batch,
)
from impcli.cli.main import cli

NAMES = ["herzjesu_0.jpg", "herzjesu_1.jpg", "sub/c.jpg"]


class Recorder:
    """A Progress that writes down what it is told."""

    def __init__(self) -> None:
        self.events: list[tuple] = []

    def start(self, stage: str, total: int) -> None:
        self.events.append(("start", stage, total))

    def update(self, note: str) -> None:
        self.events.append(("update", note))

    def advance(self) -> None:
        self.events.append(("advance",))


@pytest.fixture(scope="module")
def scene(tmp_path_factory, herzjesu) -> Path:
    folder = tmp_path_factory.mktemp("scene")
    for path in herzjesu:
        shutil.copy(path, folder / path.name)
    (folder / "sub").mkdir()
    shutil.copy(herzjesu[0], folder / "sub" / "c.jpg")
    return folder


@pytest.fixture(scope="module")
def matcher(random_weights) -> Matcher:
    return Matcher(weights=str(random_weights), max_keypoints=256, resize=320, threads=1, match_threshold=0.0)


def test_extract_then_match_from_python(tmp_path, scene, matcher):
    pairs = [("herzjesu_0.jpg", "herzjesu_1.jpg"), ("herzjesu_1.jpg", "sub/c.jpg"), ("herzjesu_0.jpg", "nope.jpg")]
    counts, progress = BatchCounts(), Recorder()
    features = extract(scene, pairs, tmp_path / "out", matcher, progress=progress, counts=counts)
    assert features == tmp_path / "out" / "features.h5"
    assert sorted(FeatureStore.open(features).names()) == NAMES
    assert counts.images == 4 and counts.images_failed == 1 and "not found" in counts.bad_images["nope.jpg"]
    assert progress.events[0] == ("start", "features", 4) and progress.events.count(("advance",)) == 4

    matches = match(pairs, features, tmp_path / "out", matcher, images=scene, counts=counts)
    assert matches == tmp_path / "out" / "matches.h5"
    assert sorted(MatchStore.open(matches).pairs()) == sorted(pairs[:2])
    assert counts.matched == 2 and counts.failed == 1
    assert (tmp_path / "out" / "failures.txt").read_text().startswith("herzjesu_0.jpg nope.jpg  # image not found")

    again = BatchCounts()
    match(pairs[:2], features, tmp_path / "out", matcher, counts=again)
    assert again.skipped == 2 and again.matched == 0  # finished pairs are not redone


def test_names_or_a_pairs_file_choose_the_images(tmp_path, scene, matcher):
    counts = BatchCounts()
    extract(scene, ["sub/c.jpg", "herzjesu_0.jpg", "sub/c.jpg"], tmp_path / "a", matcher, counts=counts)
    assert counts.images == 2 and sorted(FeatureStore.open(tmp_path / "a" / "features.h5").names()) == [
        "herzjesu_0.jpg", "sub/c.jpg"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("herzjesu_1.jpg sub/c.jpg\n")
    extract(scene, pairs, tmp_path / "b", matcher)
    assert sorted(FeatureStore.open(tmp_path / "b" / "features.h5").names()) == ["herzjesu_1.jpg", "sub/c.jpg"]


def test_library_and_cli_give_the_same_results(tmp_path, scene, matcher, random_weights):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("herzjesu_0.jpg herzjesu_1.jpg\nherzjesu_1.jpg sub/c.jpg\n")
    counts = run_batch(pairs, scene, tmp_path / "lib", matcher)
    assert (counts.pairs, counts.matched, counts.failed) == (2, 2, 0)
    result = CliRunner().invoke(cli, [str(a) for a in ["batch", pairs, "--images", scene, "--out", tmp_path / "cli",
                                                        "--weights", random_weights, *FAST_OPTIONS,
                                                        "--match-threshold", "0", "--device", "cpu", "-q"]])
    assert result.exit_code == 0, result.output
    lib, via_cli = MatchStore.open(tmp_path / "lib" / "matches.h5"), MatchStore.open(tmp_path / "cli" / "matches.h5")
    assert lib.settings == via_cli.settings
    for entry in as_entries(pairs):
        a, b = lib.read(*entry.names), via_cli.read(*entry.names)
        np.testing.assert_array_equal(a["matches"], b["matches"])
        np.testing.assert_array_equal(a["inliers"], b["inliers"])


def test_match_refuses_features_of_another_type(tmp_path, matcher):
    FeatureStore(tmp_path / "features.h5", {"features": "superpoint"})
    with pytest.raises(ImpError, match="superpoint features"):
        match([("a.jpg", "b.jpg")], tmp_path / "features.h5", tmp_path, matcher)
    with pytest.raises(ImpError, match="features file not found"):
        match([("a.jpg", "b.jpg")], tmp_path / "nothing.h5", tmp_path, matcher)


def test_pairs_from_python_are_checked_and_deduplicated():
    entries = as_entries([("a.jpg", "b.jpg"), ["a.jpg", "b.jpg"], ("b.jpg", "a.jpg")])
    assert [e.names for e in entries] == [("a.jpg", "b.jpg"), ("b.jpg", "a.jpg")]
    with pytest.raises(ImpError, match="pair 2: expected"):
        as_entries([("a.jpg", "b.jpg"), ("a.jpg",)])


def test_the_output_lock_is_reentrant_in_one_process_and_names_its_holder(tmp_path, scene, matcher):
    import os

    from impcli.batch import output_lock

    out = tmp_path / "out"
    out.mkdir()
    with output_lock(out):
        assert (out / ".lock").read_text().strip() == str(os.getpid())
        extract(scene, ["herzjesu_0.jpg"], out, matcher)  # takes the same lock again
    with output_lock(out):  # released: it can be taken again
        pass


def test_extraction_threads_store_the_same_features_in_order(tmp_path, scene, random_weights):
    # Two threads (RootSIFT side by side, one OpenCV thread each) against one: the same
    # features, every image, and a missing image recorded as such, whatever the thread count.
    import cv2

    names = ["herzjesu_0.jpg", "nope.jpg", "herzjesu_1.jpg", "sub/c.jpg", "herzjesu_0.jpg"]
    stores = {}
    for threads in (1, 2):
        matcher = Matcher(weights=str(random_weights), max_keypoints=256, resize=320, threads=threads)
        counts = BatchCounts()
        stores[threads] = FeatureStore.open(extract(scene, names, tmp_path / str(threads), matcher, counts=counts))
        assert counts.images == 4 and counts.images_failed == 1 and "not found" in counts.bad_images["nope.jpg"]
        assert cv2.getNumThreads() == threads  # OpenCV's thread count is given back
    assert sorted(stores[1].names()) == sorted(stores[2].names()) == NAMES
    for name in NAMES:
        one, two = stores[1].read(name), stores[2].read(name)
        assert np.array_equal(one.keypoints, two.keypoints) and np.array_equal(one.descriptors, two.descriptors)
