"""Fuzzing the readers of torch files: matcher weights, SuperPoint and ALIKED weights,
training checkpoints. Random bytes, a valid file cut short or with bytes changed, files
holding other objects, configs and tensors edited, and planted pickles that would run a
command if they were unpickled in full.

Each reader returns a network that fits its file or raises one ImpError line; a planted
pickle never runs.
"""

from __future__ import annotations

import io
import pickle
import warnings

import torch
from hypothesis import example, given
from hypothesis import strategies as st

from fuzzing import Planted, budget, result_or_imp_error
from impcli.features.aliked import load_aliked_net
from impcli.features.superpoint import load_superpoint_net
from impcli.models.imp import load_weights
from impcli.training.trainer import load_checkpoint

READERS = {
    "matcher": load_weights,
    "superpoint": load_superpoint_net,
    "aliked": load_aliked_net,
    "checkpoint": load_checkpoint,
}

PLAIN = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_subnormal=False) | st.text(max_size=6),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=6), children, max_size=3),
    max_leaves=8,
)




def _save(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


@budget(ci=40, long=4_000)
@given(reader=st.sampled_from(sorted(READERS)), data=st.one_of(st.binary(max_size=512), PLAIN.map(_save)))
@example(reader="matcher", data=b"PK\x03\x04")
@example(reader="superpoint", data=_save({"\n0": None}))  # a key with a line break, quoted in the error
@example(reader="matcher", data=pickle.dumps({"config": 1}))
def test_random_torch_files_are_refused(tmp_path_factory, reader, data):
    path = tmp_path_factory.mktemp("w") / "weights.pt"
    path.write_bytes(data)
    network, error = result_or_imp_error(lambda: READERS[reader](path))
    assert error is not None, f"{reader} accepted random data"


@budget(ci=20, long=1_000)
@given(reader=st.sampled_from(sorted(READERS)), protocol=st.integers(0, pickle.HIGHEST_PROTOCOL),
       zipped=st.booleans())
def test_planted_pickles_never_run(tmp_path_factory, reader, protocol, zipped):
    folder = tmp_path_factory.mktemp("planted")
    marker = folder / "ran"
    blob = {"config": {}, "state_dict": Planted(marker), "model": Planted(marker)}
    path = folder / "weights.pt"
    if zipped:
        torch.save(blob, path, pickle_protocol=max(protocol, 2))
    else:
        path.write_bytes(pickle.dumps(blob, protocol=protocol))
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        _, error = result_or_imp_error(lambda: READERS[reader](path))
    assert error is not None and not marker.exists()
    assert not [w for w in shown if "pickle protocol" in str(w.message)]  # the one line, nothing before it


@budget(ci=30, long=1_000)
@given(cut=st.one_of(st.none(), st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False), st.integers(1, 255)), max_size=6))
def test_damaged_matcher_weights_are_refused_or_load(tmp_path_factory, random_weights, cut, flips):
    data = bytearray(random_weights.read_bytes())
    for where, xor in flips:
        data[int(len(data) * where)] ^= xor
    if cut is not None:
        data = data[: int(len(data) * cut)]
    path = tmp_path_factory.mktemp("damaged") / "imp_rootsift.pt"
    path.write_bytes(bytes(data))
    loaded, error = result_or_imp_error(lambda: load_weights(path))
    if error is None:
        model, _ = loaded
        assert all(torch.isfinite(p).all() for p in model.state_dict().values())


@st.composite
def edited_blobs(draw, original: dict) -> dict:
    """The weights file's dict with its config, tensors or keys edited."""
    blob = {"config": dict(original["config"]), "state_dict": dict(original["state_dict"]), "meta": {}}
    for _ in range(draw(st.integers(1, 3))):
        part = draw(st.sampled_from(["config", "state_dict", "top"]))
        if part != "top" and (not isinstance(blob[part], dict) or not blob[part]):
            continue  # replaced by an earlier edit
        if part == "config":
            key = draw(st.sampled_from(sorted(blob["config"]) + ["unknown"]))
            blob["config"][key] = draw(PLAIN)
        elif part == "state_dict":
            key = draw(st.sampled_from(sorted(blob["state_dict"])))
            tensor = blob["state_dict"][key]
            if not isinstance(tensor, torch.Tensor) or tensor.ndim == 0:
                continue  # replaced by an earlier edit
            if not bool(torch.isfinite(tensor).all()):
                continue  # made NaN by an earlier edit: not convertible to an integer type
            blob["state_dict"][key] = draw(st.sampled_from([
                tensor.to(torch.float64), tensor.to(torch.int64), torch.full_like(tensor, float("nan")),
                torch.full_like(tensor, float("inf")), tensor.reshape(-1), tensor[..., :0], tensor.to(torch.complex64),
                torch.zeros(()), tensor.to(torch.bool),
            ]))
        else:
            key = draw(st.sampled_from(["config", "state_dict", "meta"]))
            blob[key] = draw(PLAIN)
    return blob


@budget(ci=40, long=800)
@given(data=st.data())
def test_edited_matcher_weights_are_refused_or_load(tmp_path_factory, random_weights, data):
    original = torch.load(random_weights, weights_only=True)
    blob = data.draw(edited_blobs(original))
    path = tmp_path_factory.mktemp("edited") / "imp_rootsift.pt"
    torch.save(blob, path)
    loaded, error = result_or_imp_error(lambda: load_weights(path))
    if error is None:
        model, _ = loaded
        for name, tensor in model.state_dict().items():
            assert torch.isfinite(tensor).all(), f"{name} loaded with NaN or infinity"
