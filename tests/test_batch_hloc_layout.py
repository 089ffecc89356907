"""features.h5 and matches.h5 read back the way hloc reads them (issue 23, hloc compatibility).

The readers below restate hloc's documented access (hloc/utils/io.py and parsers.py:
`names_to_pair`, `find_pair`, `get_keypoints`, `get_matches`) so that hloc itself need not
be installed: per image `hfile[name]` with `keypoints` (N, 2), `descriptors` (D, N),
`scores`, `image_size`; per pair `hfile[names_to_pair(name0, name1)]` (or the reverse order)
with `matches0` (-1 where unmatched) and `matching_scores0`. A subfolder name is the case
that needs our soft links.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from impcli import ImpError, Matcher
from impcli.batch import FeatureStore, MatchStore, extract, match

NAMES = ["herzjesu_0.jpg", "herzjesu_1.jpg", "sub/c.jpg"]
PAIRS = [("herzjesu_0.jpg", "herzjesu_1.jpg"), ("sub/c.jpg", "herzjesu_1.jpg")]


# --- hloc's readers, as documented ----------------------------------------------------------

def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    for pair, reverse in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True)):
        if pair in hfile:
            return pair, reverse
    raise ValueError(f"Could not find pair {(name0, name1)}")


def get_keypoints(path: Path, name: str) -> np.ndarray:
    with h5py.File(str(path), "r") as hfile:
        return hfile[name]["keypoints"].__array__()


def get_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(str(path), "r") as hfile:
        pair, reverse = find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores[idx]


# --- the test ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def written(tmp_path_factory, herzjesu, random_weights) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("scene")
    for path in herzjesu:
        shutil.copy(path, folder / path.name)
    (folder / "sub").mkdir()
    shutil.copy(herzjesu[0], folder / "sub" / "c.jpg")
    out = tmp_path_factory.mktemp("out")
    matcher = Matcher(weights=str(random_weights), max_keypoints=256, resize=320, threads=1, match_threshold=0.0)
    features = extract(folder, NAMES, out, matcher)
    return features, match(PAIRS, features, out, matcher, images=folder)


def test_features_in_hloc_layout(written):
    features, _ = written
    store = FeatureStore.open(features)
    with h5py.File(features, "r") as f:
        for name in NAMES:
            ours = store.read(name)
            g = f[name]  # hloc's path, a soft link for sub/c.jpg
            np.testing.assert_array_equal(get_keypoints(features, name), ours.keypoints)
            assert g["descriptors"].shape == (128, len(ours))  # D x N
            np.testing.assert_array_equal(g["descriptors"][()].T, ours.descriptors)
            np.testing.assert_array_equal(g["scores"][()], ours.scores)
            assert tuple(g["image_size"][()]) == ours.image_size == (640, 427)
        assert isinstance(f.get("sub/c.jpg", getlink=False), h5py.Group)
    assert sorted(store.names()) == sorted(NAMES)  # each image once, links or not


@pytest.mark.parametrize("name0, name1", PAIRS + [(b, a) for a, b in PAIRS])
def test_matches_in_hloc_layout_either_order(written, name0, name1):
    _, matches = written
    stored = MatchStore.open(matches)
    a, b = (name0, name1) if stored.is_complete(name0, name1) else (name1, name0)
    ours = stored.read(a, b)
    got, scores = get_matches(matches, name0, name1)
    expected = ours["matches"] if (a, b) == (name0, name1) else ours["matches"][:, ::-1]
    order = np.argsort(ours["matches"][:, 0])  # hloc lists matches by keypoint of image 0
    np.testing.assert_array_equal(got, expected[order])
    np.testing.assert_allclose(scores, ours["scores"][order])
    assert len(got) > 0


def test_hloc_matches0_covers_every_keypoint_of_image0(written):
    features, matches = written
    with h5py.File(matches, "r") as f:
        g = f[names_to_pair("sub/c.jpg", "herzjesu_1.jpg")]  # 'sub-c.jpg/herzjesu_1.jpg'
        assert len(g["matches0"]) == len(get_keypoints(features, "sub/c.jpg"))
        assert g["matches0"].dtype.kind == "i" and g["matches0"][()].min() >= -1
        assert {"F", "inliers", "matches", "scores"} <= set(g)  # our geometry stays beside hloc's
    assert sorted(MatchStore.open(matches).pairs()) == sorted(PAIRS)  # each pair once


def test_files_of_the_old_layout_are_refused(tmp_path):
    path = tmp_path / "features.h5"
    FeatureStore(path, {"features": "rootsift"})
    with h5py.File(path, "a") as f:
        del f.attrs["layout"]  # what files written before the hloc layout look like
    with pytest.raises(ImpError, match="older impcli"):
        FeatureStore(path, {"features": "rootsift"})
