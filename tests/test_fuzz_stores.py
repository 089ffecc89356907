"""Fuzzing the readers of a batch's HDF5 stores (features.h5, matches.h5) and of its COLMAP
export: files that are random bytes or cut short, groups with datasets missing, of the wrong
shape or type, NaN keypoints, match indices out of range, a group replaced by a dataset.

Every read (open, names, pairs, membership, read, the COLMAP export) either gives data that
fits (checked here) or raises one ImpError line: a damaged file must never become a
traceback, nor a database of wrong matches.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from fuzzing import budget, result_or_imp_error
from impcli.batch.colmap import export_colmap
from impcli.batch.stores import FeatureStore, MatchStore, escape_name, pair_key
from impcli.features.base import Features
from impcli.pipeline.trace import BlockEntry

SETTINGS = {"features": "rootsift", "max_keypoints": 8}
NAMES = ("a.jpg", "sub/b.jpg")
COUNTS = {"a.jpg": 5, "sub/b.jpg": 4}
DIM = 3


def write_valid(folder: Path) -> tuple[Path, Path]:
    """features.h5 with two images and matches.h5 with their pair, as a batch writes them."""
    rng = np.random.default_rng(0)
    features = FeatureStore(folder / "features.h5", SETTINGS)
    for name in NAMES:
        n = COUNTS[name]
        features.write(name, Features(rng.uniform(0, 30, (n, 2)).astype(np.float32), rng.uniform(0, 1, n).astype(np.float32),
                                      rng.normal(size=(n, DIM)).astype(np.float32), (32, 24)))
    matches = MatchStore(folder / "matches.h5", SETTINGS)
    result = SimpleNamespace(
        matches=np.array([[0, 1], [2, 3], [4, 0]]), scores=np.array([0.9, 0.4, 0.2]), inliers=np.array([1, 0, 1]),
        keypoints0=np.zeros((5, 2)), F=np.eye(3)[::-1], E=None, R=None, t=None, num_matches=3, num_inliers=2,
        iterations=[BlockEntry(1, 5, 4, matches=3)], flags=[], timing={}, config={},
    )
    matches.write(*NAMES, result)
    return features.path, matches.path


#: Values a dataset or attribute may be replaced with.
ARRAYS = st.one_of(
    st.sampled_from([np.zeros((0,)), np.zeros((3, 3)), np.full((5, 2), np.nan, np.float32), np.full((4, 2), np.inf),
                     np.array([[0, 99], [-5, 1]]), np.array([[2**40, 0]]), np.array(["x", "y"], dtype="S1"),
                     np.arange(7, dtype=np.uint8), np.array([1.5, 2.5]), np.array([-1, -1, -1]),
                     np.array([0, 0]), np.array([10**9, 10**9]), np.array(3.0), np.ones((5, 2, 2))]),
    st.integers(-3, 3).map(lambda n: np.full((abs(n) + 1, 2), float(n))),
)


@st.composite
def damage(draw) -> list[tuple[str, str, object]]:
    """Edits: (which file, HDF5 path, what to do there)."""
    paths = {
        "features": [escape_name(n) for n in NAMES] + [f"{escape_name(n)}/{d}" for n in NAMES
                                                       for d in ("keypoints", "descriptors", "scores", "image_size")],
        "matches": [pair_key(*NAMES), escape_name(NAMES[0])] + [f"{pair_key(*NAMES)}/{d}" for d in
                                                                ("matches", "scores", "inliers", "F", "matches0")],
    }
    edits = []
    for _ in range(draw(st.integers(1, 3))):
        which = draw(st.sampled_from(["features", "matches"]))
        where = draw(st.sampled_from(paths[which]))
        what = draw(st.one_of(st.just("delete"), st.just("dataset"), ARRAYS,
                              st.tuples(st.sampled_from(["name", "image_size", "complete", "name0", "iterations",
                                                         "flags", "num_matches"]),
                                        st.one_of(st.just("delete"), ARRAYS, st.text(max_size=5), st.booleans()))))
        edits.append((which, where, what))
    return edits


def apply(files: dict[str, Path], edits) -> None:
    for which, where, what in edits:
        with h5py.File(files[which], "a") as f:
            if where not in f:
                continue
            if isinstance(what, tuple):  # an attribute of the object at `where`
                key, value = what
                if isinstance(value, str) and value == "delete":
                    if key in f[where].attrs:
                        del f[where].attrs[key]
                else:
                    f[where].attrs[key] = value
                continue
            del f[where]
            if isinstance(what, str) and what == "dataset":
                f[where] = np.zeros(3)  # a dataset where a group belongs
            elif not isinstance(what, str):
                f[where] = what


def check_features(features: Features) -> None:
    n = len(features.keypoints)
    assert features.keypoints.shape == (n, 2) and np.all(np.isfinite(features.keypoints))
    assert features.scores.shape == (n,) and np.all(np.isfinite(features.scores))
    assert features.descriptors.ndim == 2 and features.descriptors.shape[0] == n
    assert np.all(np.isfinite(features.descriptors))
    assert len(features.image_size) == 2 and min(features.image_size) >= 1


def read_everything(features_path: Path, matches_path: Path, folder: Path) -> None:
    """Every read a batch, a resume or an export makes; results checked as they come."""
    features = FeatureStore.open(features_path)
    counts = {}
    for name in features.names():
        if name in features:
            read = features.read(name)
            check_features(read)
            counts[name] = len(read.keypoints)
    matches = MatchStore.open(matches_path)
    for name0, name1 in matches.pairs():
        if matches.is_complete(name0, name1):
            m = matches.read(name0, name1)
            count = len(m["matches"])
            assert m["matches"].shape == (count, 2) and (count == 0 or m["matches"].min() >= 0)
            assert m["scores"].shape == (count,) and m["inliers"].shape == (count,)
            for key, shape in (("F", (3, 3)), ("E", (3, 3)), ("R", (3, 3)), ("t", (3,))):
                assert m[key] is None or (m[key].shape == shape and np.all(np.isfinite(m[key])))
    FeatureStore(features_path, SETTINGS)  # resuming with the same settings
    MatchStore(matches_path, SETTINGS)
    database = folder / "database.db"
    export_colmap(database, [NAMES], features_path, matches_path)
    check_database(database, counts)


def check_database(database: Path, counts: dict[str, int]) -> None:
    """Every match in the exported database indexes a keypoint of its images."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        images = {image.image_id: image for image in db.read_all_images()}
        keypoints = {i: len(db.read_keypoints(i)) for i in images}
        pair_ids, all_matches = db.read_all_matches()
        for pair_id, m in zip(pair_ids, all_matches):
            id0, id1 = pycolmap.pair_id_to_image_pair(pair_id)
            if len(m):
                assert m[:, 0].max() < keypoints[id0] and m[:, 1].max() < keypoints[id1]
    finally:
        db.close()


@budget(ci=40, long=1_500)
@given(edits=damage())
@example(edits=[("features", "a.jpg/keypoints", np.full((5, 2), np.nan, np.float32))])
@example(edits=[("matches", "a.jpg/sub%2Fb.jpg/matches", np.array([[0, 99], [-5, 1]]))])
@example(edits=[("features", "a.jpg", "dataset")])
@example(edits=[("matches", "a.jpg", "dataset")])
@example(edits=[("features", "a.jpg/keypoints", "delete")])
@example(edits=[("features", "a.jpg", ("name", "delete"))])
def test_damaged_stores_are_refused_or_read_whole(tmp_path_factory, edits):
    folder = tmp_path_factory.mktemp("stores")
    features, matches = write_valid(folder)
    apply({"features": features, "matches": matches}, edits)
    result_or_imp_error(lambda: read_everything(features, matches, folder))


def test_the_undamaged_stores_export(tmp_path):
    features, matches = write_valid(tmp_path)
    read_everything(features, matches, tmp_path)
    assert (tmp_path / "database.db").is_file()


@budget(ci=30, long=2_500)
@given(which=st.sampled_from(["features", "matches"]), cut=st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False),
       noise=st.one_of(st.none(), st.binary(min_size=1, max_size=64)))
def test_cut_or_random_store_files_are_refused_or_read(tmp_path_factory, which, cut, noise):
    folder = tmp_path_factory.mktemp("cut")
    files = dict(zip(("features", "matches"), write_valid(folder)))
    data = files[which].read_bytes()
    files[which].write_bytes(noise if noise is not None else data[: int(len(data) * cut)])
    result_or_imp_error(lambda: read_everything(files["features"], files["matches"], folder))


def test_a_truncated_store_is_reported_at_once_as_unreadable(tmp_path):
    """HDF5 says "truncated file: ... sblock->base_addr"; "sblock" once passed for a lock held
    elsewhere, so a cut file was retried for 10 s and then called locked by another process."""
    import time

    features, _ = write_valid(tmp_path)
    features.write_bytes(features.read_bytes()[:2000])
    start = time.monotonic()
    _, error = result_or_imp_error(lambda: FeatureStore.open(features))
    assert error is not None and "not a readable HDF5 file" in str(error) and "locked" not in str(error)
    assert time.monotonic() - start < 5.0
