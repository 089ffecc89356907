"""Pair generation for reconstructions: exhaustive, sequential, retrieval (VLAD), pairs files."""

from __future__ import annotations

import numpy as np
import pytest

from impcli import ImpError
from impcli.reconstruction.pairs import (
    exhaustive_pairs,
    list_images,
    make_pairs,
    pairs_from_file,
    parse_pairs_spec,
    retrieval_pairs,
    retrieval_recall,
    sequential_pairs,
)
from impcli.reconstruction.retrieval import build_vocabulary, most_similar, vlad

NAMES = [f"{i:02d}.jpg" for i in range(6)]


def test_exhaustive_has_every_pair_once():
    pairs = exhaustive_pairs(NAMES[::-1])
    assert len(pairs) == 15 and len(set(pairs)) == 15
    assert all(a < b for a, b in pairs)


def test_sequential_pairs_each_image_with_the_next_n():
    assert sequential_pairs(NAMES[:5], 2) == [
        ("00.jpg", "01.jpg"), ("00.jpg", "02.jpg"), ("01.jpg", "02.jpg"), ("01.jpg", "03.jpg"),
        ("02.jpg", "03.jpg"), ("02.jpg", "04.jpg"), ("03.jpg", "04.jpg"),
    ]
    with pytest.raises(ImpError, match="overlap"):
        sequential_pairs(NAMES, 0)


@pytest.mark.parametrize("text, kind, number", [("exhaustive", "exhaustive", 0), ("sequential:3", "sequential", 3),
                                                ("retrieval:20", "retrieval", 20)])
def test_parse_pairs_spec(text, kind, number):
    spec = parse_pairs_spec(text)
    assert (spec.kind, spec.number) == (kind, number)
    assert str(spec) == text


@pytest.mark.parametrize("text", ["retrieval:x", "sequential:0", "nearest:5", "no/such/file.txt"])
def test_bad_pairs_spec_is_one_error(text):
    with pytest.raises(ImpError, match="--pairs"):
        parse_pairs_spec(text)


def test_pairs_file(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("01.jpg 00.jpg\n# a comment\n00.jpg 01.jpg\n02.jpg 03.jpg\n")
    spec = parse_pairs_spec(str(path))
    assert spec.kind == "file"
    assert make_pairs(spec, NAMES) == [("00.jpg", "01.jpg"), ("02.jpg", "03.jpg")]
    path.write_text("00.jpg ../secret.jpg\n")
    with pytest.raises(ImpError, match="not an image of the folder"):
        pairs_from_file(path, NAMES)


def test_list_images(tmp_path):
    (tmp_path / "sub").mkdir()
    for name in ("b.JPG", "a.png", "sub/c.jpg", "notes.txt", ".hidden.jpg"):
        (tmp_path / name).write_bytes(b"")
    assert list_images(tmp_path) == ["a.png", "b.JPG", "sub/c.jpg"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImpError, match="no images"):
        list_images(tmp_path / "empty")
    with pytest.raises(ImpError, match="not found"):
        list_images(tmp_path / "missing")


def _two_places(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Six images of two places: 0-2 show one set of structures, 3-5 another (descriptors
    drawn around each place's own centres, with noise)."""
    places = [rng.normal(size=(20, 32)), rng.normal(size=(20, 32))]
    images = {}
    for i, name in enumerate(NAMES):
        centres = places[i // 3]
        picks = rng.integers(0, len(centres), size=200)
        d = centres[picks] + 0.3 * rng.normal(size=(200, 32))
        images[name] = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    return images


def test_retrieval_finds_the_images_of_the_same_place():
    images = _two_places(np.random.default_rng(0))
    pairs = retrieval_pairs(images, k=2, words=16)
    same_place = {(a, b) for a, b in exhaustive_pairs(NAMES) if int(a[:2]) // 3 == int(b[:2]) // 3}
    assert set(pairs) == same_place  # each image's two neighbours are the other two of its place


def test_vlad_is_unit_and_empty_is_zero():
    rng = np.random.default_rng(1)
    vocabulary = build_vocabulary([rng.normal(size=(300, 8))], words=4)
    assert vocabulary.shape == (4, 8)
    v = vlad(rng.normal(size=(50, 8)), vocabulary)
    assert v.shape == (32,) and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    assert not vlad(np.zeros((0, 8)), vocabulary).any()


def test_vocabulary_shrinks_to_the_descriptors_there_are():
    assert build_vocabulary([np.eye(3, dtype=np.float32)], words=64).shape == (3, 3)
    with pytest.raises(ImpError, match="no descriptors"):
        build_vocabulary([np.zeros((0, 8))])


def test_most_similar_ranks_by_cosine():
    vectors = {"a": np.array([1.0, 0.0]), "b": np.array([0.8, 0.6]), "c": np.array([0.0, 1.0])}
    assert most_similar(vectors, 1) == {"a": ["b"], "b": ["a"], "c": ["b"]}
    assert most_similar(vectors, 5)["a"] == ["b", "c"]  # k beyond the collection: everything else
    with pytest.raises(ImpError):
        most_similar(vectors, 0)


def test_retrieval_recall_by_hand():
    verified = {("a", "b"): 100, ("a", "c"): 40, ("b", "c"): 3, ("c", "d"): 15}
    # Good pairs (>= 15 inliers): ab, ac, cd. The candidates hold ab (as ba) and cd: 2 of 3.
    assert retrieval_recall([("b", "a"), ("c", "d"), ("b", "c")], verified) == pytest.approx(2 / 3)
    assert retrieval_recall([], {("a", "b"): 2}) == 1.0  # nothing to find
