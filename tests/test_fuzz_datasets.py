"""Fuzzing the readers of training data: cache shards (`imp train --data`) and MegaDepth
scene-info .npz files (read without running pickles).

A shard either reads whole, every pair's arrays fitting each other, or is refused with one
ImpError line; a planted pickle never runs.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from fuzzing import Planted, budget, result_or_imp_error
from impcli.datasets.cache import load_cache
from impcli.datasets.safe_npz import load_npz


def valid_shard() -> dict[str, np.ndarray]:
    """Two pairs in the layout of impcli.datasets.cache (3 + 2 and 2 + 4 keypoints)."""
    rng = np.random.default_rng(0)
    n0, n1 = 5, 6
    arrays = {"seeds": np.array([3, 4], np.int64), "kinds": np.array(["planar", "box"], "<U16"),
              "image_size0": np.array([[64, 48]] * 2, np.int32), "image_size1": np.array([[64, 48]] * 2, np.int32),
              "K0": np.tile(np.eye(3), (2, 1, 1)), "K1": np.tile(np.eye(3), (2, 1, 1)),
              "R": np.tile(np.eye(3), (2, 1, 1)), "t": np.array([[1.0, 0, 0]] * 2),
              "offsets0": np.array([0, 3, 5]), "offsets1": np.array([0, 2, 6]),
              "match_offsets": np.array([0, 2, 3]), "matches": np.array([[0, 1], [2, 0], [1, 3]], np.int16)}
    for v, n in ((0, n0), (1, n1)):
        arrays[f"keypoints{v}"] = rng.uniform(0, 48, (n, 2)).astype(np.float32)
        arrays[f"scores{v}"] = rng.uniform(0, 1, n).astype(np.float32)
        arrays[f"descriptors{v}"] = rng.normal(size=(n, 4)).astype(np.float16)
        arrays[f"unmatched{v}"] = np.zeros(n, bool)
    return arrays


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


REPLACEMENTS = st.sampled_from([
    np.zeros((0,)), np.zeros((3, 3)), np.full((5, 2), np.nan, np.float32), np.array([0, 3, 99]), np.array([0, 5, 3]),
    np.array([[0, 40], [-1, 0], [1, 1]]), np.array(["a", "b"]), np.arange(7, dtype=np.uint8), np.array(2.0),
    np.array([[1, 2]], np.int16), np.array([0, 2, 5]), np.ones((2, 3, 3)) * np.inf, np.array([3, 4, 5]),
])


def read_all(folder: Path) -> None:
    """Open the cache and read every pair, checking that its arrays fit."""
    cache = load_cache(folder)
    for index in range(len(cache)):
        item = cache[index]
        for v in (0, 1):
            n = len(item[f"keypoints{v}"])
            assert item[f"keypoints{v}"].shape == (n, 2) and item[f"scores{v}"].shape == (n,)
            assert len(item[f"descriptors{v}"]) == n and item[f"unmatched{v}"].shape == (n,)
            if len(item["matches"]):
                assert 0 <= item["matches"][:, v].min() and item["matches"][:, v].max() < n
        assert item["K0"].shape == (3, 3) and item["t"].shape == (3,)


@budget(ci=40, long=4_000)
@given(edits=st.lists(st.tuples(st.sampled_from(sorted(valid_shard())), st.one_of(st.just(None), REPLACEMENTS)),
                      min_size=1, max_size=3))
@example(edits=[("matches", np.array([[0, 40], [-1, 0], [1, 1]]))])
@example(edits=[("keypoints0", None)])
@example(edits=[("offsets0", np.array([0, 3, 99]))])
@example(edits=[("keypoints0", np.full((5, 2), np.nan, np.float32))])
@example(edits=[("keypoints0", np.array(2.0))])  # a 0-d array: len() raised TypeError
def test_edited_shards_are_refused_or_read_whole(tmp_path_factory, edits):
    arrays = valid_shard()
    for key, value in edits:
        if value is None:
            arrays.pop(key, None)
        else:
            arrays[key] = value
    folder = tmp_path_factory.mktemp("cache")
    (folder / "shard_3_2.npz").write_bytes(_npz(arrays))
    result_or_imp_error(lambda: read_all(folder))


@budget(ci=30, long=4_000)
@given(cut=st.one_of(st.none(), st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)), noise=st.one_of(st.none(), st.binary(max_size=256)))
def test_cut_or_random_shards_are_refused_or_read_whole(tmp_path_factory, cut, noise):
    data = _npz(valid_shard())
    folder = tmp_path_factory.mktemp("cutcache")
    (folder / "shard_3_2.npz").write_bytes(noise if noise is not None else data[: int(len(data) * (cut or 1.0))])
    result_or_imp_error(lambda: read_all(folder))


def test_the_unedited_shard_reads(tmp_path):
    (tmp_path / "shard_3_2.npz").write_bytes(_npz(valid_shard()))
    read_all(tmp_path)
    assert len(load_cache(tmp_path)) == 2




@budget(ci=30, long=4_000)
@given(members=st.dictionaries(st.sampled_from(["image_paths", "depth_paths", "poses", "x.npy", "pair_infos"]),
                               st.one_of(st.binary(max_size=64), st.sampled_from(["planted", "objects", "plain"])),
                               max_size=4))
def test_scene_info_files_are_refused_or_read(tmp_path_factory, members):
    """load_npz: arrays, object arrays of plain values, nothing else; a planted pickle never runs."""
    folder = tmp_path_factory.mktemp("npz")
    marker = folder / "ran"
    path = folder / "scene.npz"
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            buffer = io.BytesIO()
            if content == "planted":
                array = np.empty(1, object)
                array[0] = Planted(marker)
                np.save(buffer, array, allow_pickle=True)
            elif content == "objects":
                np.save(buffer, np.array(["a.jpg", None, np.zeros(2)], object), allow_pickle=True)
            elif content == "plain":
                np.save(buffer, np.arange(4.0))
            else:
                buffer.write(content)
            archive.writestr(name if name.endswith(".npy") else f"{name}.npy", buffer.getvalue())
    arrays, error = result_or_imp_error(lambda: load_npz(path, "scene info"))
    assert not marker.exists()
    if error is None:
        assert all(isinstance(a, np.ndarray) for a in arrays.values())
