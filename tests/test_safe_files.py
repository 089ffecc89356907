"""No file the project reads can run code: npz pickles, checkpoints, weights (issue 19, 1-2)."""

from __future__ import annotations

import ast
import os
import re
from pathlib import Path

import numpy as np
import pytest

from impcli import ImpError
from impcli.datasets.safe_npz import load_npz
from impcli.datasets.scenes import read_scene_info

SRC = Path(__file__).resolve().parents[1] / "src"


class _Exploit:
    """Unpickling this runs a shell command that creates `marker`."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_scene_info_file_whose_pickle_calls_os_system_is_refused_unexecuted(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.npz"
    np.savez(evil, image_paths=np.array([_Exploit(marker)], dtype=object), depth_paths=np.array(["d"], dtype=object),
             intrinsics=np.eye(3)[None], poses=np.eye(4)[None], overlap_matrix=np.ones((1, 1)))
    # The file really is an exploit: numpy's own unpickling runs the command.
    np.load(evil, allow_pickle=True)["image_paths"]
    assert marker.exists()
    marker.unlink()

    with pytest.raises(ImpError, match=r"refused to read scene info .*posix\.system|refused to read scene info .*os\.system"):
        read_scene_info(evil, tmp_path)
    assert not marker.exists()


def test_a_megadepth_like_scene_info_with_object_arrays_still_loads(tmp_path):
    info = {
        "image_paths": np.array(["Undistorted_SfM/0001/images/a.jpg", None, "Undistorted_SfM/0001/images/c.jpg"],
                                dtype=object),
        "depth_paths": np.array(["a.h5", None, "c.h5"], dtype=object),
        "intrinsics": np.array([np.diag([500.0, 500.0, 1.0]), None, np.diag([400.0, 400.0, 1.0])], dtype=object),
        "poses": np.array([np.eye(4), None, np.eye(4)], dtype=object),
        "pair_infos": np.array([((0, 2), 0.4, np.arange(3)), ((0, 1), 0.5, None)], dtype=object),
        "depth_max": np.float64(12.5),
    }
    np.savez(tmp_path / "s.npz", **info)
    arrays = load_npz(tmp_path / "s.npz")
    assert arrays["image_paths"][1] is None and arrays["image_paths"][2].endswith("c.jpg")
    assert np.array_equal(arrays["intrinsics"][2], np.diag([400.0, 400.0, 1.0]))
    assert np.array_equal(arrays["pair_infos"][0][2], np.arange(3))
    pairs = read_scene_info(tmp_path / "s.npz", tmp_path)
    assert [p.name for p in pairs] == ["s/0-2"]  # the pair with a missing image is dropped
    assert pairs[0].view1.K[0, 0] == 400.0


def test_plain_npz_and_broken_files_give_one_line(tmp_path):
    np.savez(tmp_path / "plain.npz", a=np.arange(4), b=np.ones((2, 2), np.float32))
    arrays = load_npz(tmp_path / "plain.npz")
    assert arrays["a"].tolist() == [0, 1, 2, 3] and arrays["b"].dtype == np.float32
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ImpError, match="not an .npz file"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(ImpError, match="not found"):
        load_npz(tmp_path / "missing.npz")


def _calls(name: str) -> list[tuple[str, ast.Call]]:
    """Every call of `<something>.name(...)` in src/, with its `file:line`."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == name:
                found.append((f"{path.relative_to(SRC)}:{node.lineno}", node))
    return found


def _keyword(call: ast.Call, name: str):
    for keyword in call.keywords:
        if keyword.arg == name:
            return keyword.value.value if isinstance(keyword.value, ast.Constant) else "not a constant"
    return None


def test_no_source_file_unpickles_without_restriction():
    torch_loads = _calls("load")
    assert any("weights_only" in ast.dump(call) for _, call in torch_loads)  # the scan sees the calls
    unsafe = [where for where, call in torch_loads
              if isinstance(call.func.value, ast.Name) and call.func.value.id == "torch"
              and _keyword(call, "weights_only") is not True]
    assert unsafe == [], "torch.load without weights_only=True"
    pickling = [where for where, call in torch_loads if _keyword(call, "allow_pickle") not in (None, False)]
    assert pickling == [], "np.load with allow_pickle"
    text = "\n".join(p.read_text() for p in SRC.rglob("*.py"))
    assert not re.search(r"allow_pickle\s*=\s*True", text)


def _fake_pairs(count: int = 4) -> list[dict]:
    from test_training import fake_pair

    return [fake_pair(n0=160, n1=150, matches=60, seed=i) for i in range(count)]


def _trainer(out: Path, steps: int):
    from impcli.models.imp import IMPConfig
    from impcli.training.trainer import TrainConfig, Trainer

    cfg = TrainConfig(train_dir="unused", out_dir=str(out), steps=steps, batch_size=1, num_keypoints=128,
                      min_keypoints=64, checkpoint_every=1, threads=1, warmup_steps=1,
                      model=IMPConfig(num_blocks=1))
    return Trainer(cfg, _fake_pairs(), log=lambda s: None)


def test_a_checkpoint_resumes_with_weights_only_and_a_planted_one_is_refused_unexecuted(tmp_path):
    import torch

    _trainer(tmp_path / "run", 2).run()
    resumed = _trainer(tmp_path / "run", 3)
    assert resumed.step == 2 and resumed.optimizer.state  # Adam's moments came back
    resumed.run()
    assert resumed.step == 3

    marker = tmp_path / "pwned"
    evil = tmp_path / "evil"
    evil.mkdir()
    torch.save({"model": {}, "optimizer": _Exploit(marker), "step": 0, "rng": {}, "torch_rng": None, "config": {}},
               evil / "checkpoint.pt")
    with pytest.raises(ImpError, match="not a training checkpoint file: it holds objects other than tensors .*refused unread"):
        _trainer(evil, 1)
    assert not marker.exists()

    torch.save({"model": {}}, evil / "checkpoint.pt")
    with pytest.raises(ImpError, match="missing key optimizer, step"):
        _trainer(evil, 1)
    (evil / "checkpoint.pt").write_bytes(b"garbage")
    with pytest.raises(ImpError, match="not a training checkpoint file: unpickling failed"):
        _trainer(evil, 1)
