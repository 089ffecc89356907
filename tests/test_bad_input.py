"""Bad input gets one clear line: overwrites, implausible K, broken results and weights (issue 19)."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from conftest import FAST_OPTIONS
from impcli import ImpError
from impcli.cli.main import cli
from impcli.geometry.pose import implausible_camera
from impcli.models.imp import IMP, IMPConfig, load_model, save_model

FAST = [*FAST_OPTIONS, "--match-threshold", "0"]


def run(args) -> "object":
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def one_line_error(result, *phrases: str) -> str:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    for phrase in phrases:
        assert phrase in lines[0], lines[0]
    return lines[0]


# --- imp match never writes over an input (item 4) -----------------------------------------------


@pytest.mark.parametrize("option", ["--out", "--viz"])
@pytest.mark.parametrize("how", ["same path", "other spelling", "hard link"])
def test_match_refuses_to_overwrite_an_input(option, how, herzjesu, tmp_path, random_weights):
    a, b = tmp_path / "a.jpg", tmp_path / "b.jpg"
    shutil.copy(herzjesu[0], a)
    shutil.copy(herzjesu[1], b)
    before = a.read_bytes()
    target = {"same path": a, "other spelling": tmp_path / "sub" / ".." / "a.jpg", "hard link": tmp_path / "link.jpg"}[how]
    (tmp_path / "sub").mkdir()
    if how == "hard link":
        os.link(a, target)
    result = run(["match", a, b, option, target, "--weights", random_weights, *FAST])
    one_line_error(result, "input image A", "refusing to overwrite")
    assert a.read_bytes() == before
    result = run(["match", a, b, option, b, "--weights", random_weights, *FAST])
    one_line_error(result, "input image B")


def test_match_refuses_out_and_viz_on_one_file(herzjesu, tmp_path, random_weights):
    result = run(["match", *herzjesu, "--out", tmp_path / "r", "--viz", tmp_path / "r", "--weights", random_weights])
    one_line_error(result, "name the same file")


# --- intrinsics (item 10) --------------------------------------------------------------------------


def test_a_missing_intrinsics_file_says_file_not_found(herzjesu, random_weights):
    result = run(["match", *herzjesu, "--K0", "nosuch.txt", "--K1", "500,500,320,213", "--weights", random_weights])
    one_line_error(result, "--K0: file not found: nosuch.txt")


@pytest.mark.parametrize("K, reason", [
    ("1e-9,1e-9,320,213", "focal length"),
    ("-500,500,320,213", "positive"),
    ("500,500,90000,213", "principal point"),
    ("500,5000.1,320,213", "differ"),
    ("500,3000,320,0,500,213,0,0,1", "skew"),
])
def test_implausible_intrinsics_are_refused_with_the_reason(K, reason, herzjesu, random_weights):
    result = run(["match", *herzjesu, "--K0", K, "--K1", "500,500,320,213", "--weights", random_weights, *FAST])
    one_line_error(result, reason)


def test_plausible_cameras_pass(herzjesu, random_weights):
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 213.0], [0.0, 0.0, 1.0]])
    assert implausible_camera(K, (640, 427)) is None
    off_centre = K.copy()
    off_centre[0, 2] = -200.0  # a crop moves the principal point, even outside the image
    assert implausible_camera(off_centre, (640, 427)) is None
    assert "focal" in implausible_camera(np.diag([2.0, 2.0, 1.0]), (640, 427))
    result = run(["match", *herzjesu, "--focal", "1e-9", "--weights", random_weights, *FAST])
    one_line_error(result, "implausible intrinsics K0: focal length 1e-09 px")


# --- imp viz validates the whole result (item 8) ---------------------------------------------------


@pytest.fixture(scope="module")
def result_json(tmp_path_factory, herzjesu, random_weights):
    folder = tmp_path_factory.mktemp("viz")
    out = folder / "res.json"
    assert run(["match", *herzjesu, "--out", out, "--weights", random_weights, *FAST]).exit_code == 0
    return json.loads(out.read_text())


@pytest.mark.parametrize("case, phrase", [
    ("list", "holds a list"),
    ("index out of range", "match indices into keypoints1"),
    ("negative index", "match indices into keypoints0"),
    ("inlier mask size", "inliers must hold one value per match"),
    ("scores size", "scores must hold one value per match"),
    ("F shape", "F must be a finite 3x3"),
    ("no images", "missing key 'images'"),
    ("ragged keypoints", "not an impcli result"),
])
def test_viz_refuses_an_inconsistent_result_before_plotting(case, phrase, result_json, tmp_path):
    data = json.loads(json.dumps(result_json))
    if case == "list":
        data = [data]
    elif case == "index out of range":
        data["matches"][0][1] = len(data["keypoints1"]) + 5
    elif case == "negative index":
        data["matches"][-1][0] = -1
    elif case == "inlier mask size":
        data["inliers"] = data["inliers"][:-1]
    elif case == "scores size":
        data["scores"].append(0.5)
    elif case == "F shape":
        data["F"] = [1.0, 2.0]
    elif case == "no images":
        del data["images"]
    elif case == "ragged keypoints":
        data["keypoints0"][0] = [1.0]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    one_line_error(run(["viz", path, "--out", tmp_path / "p.png"]), phrase)
    assert not (tmp_path / "p.png").exists()


def test_viz_refuses_to_overwrite_its_result(result_json, tmp_path):
    path = tmp_path / "res.json"
    path.write_text(json.dumps(result_json))
    one_line_error(run(["viz", path, "--out", path]), "refusing to overwrite")
    assert json.loads(path.read_text()) == result_json


# --- weights files (item 8) ------------------------------------------------------------------------


def test_an_absurd_weights_config_is_refused_before_allocating(tmp_path, herzjesu):
    save_model(IMP(IMPConfig(num_blocks=1)), tmp_path / "w.pt")
    blob = torch.load(tmp_path / "w.pt", weights_only=True)
    blob["config"]["descriptor_dim"] = 10**6
    torch.save(blob, tmp_path / "huge.pt")
    result = run(["match", *herzjesu, "--weights", tmp_path / "huge.pt"])
    one_line_error(result, "descriptor_dim must be a whole number in 1..4096, got 1000000")

    # Within the bounds but wider than the tensors in the file: refused from the shapes alone,
    # with the network built on the meta device (no memory) for the comparison.
    blob["config"]["descriptor_dim"] = 4096
    blob["config"]["encoder_layers"] = [4096] * 16
    torch.save(blob, tmp_path / "wide.pt")
    with pytest.raises(ImpError, match="does not fit the IMP network its config describes"):
        load_model(tmp_path / "wide.pt")


@pytest.mark.parametrize("content, phrase", [
    (b"not a torch file", "not a matcher weights file: unpickling failed"),
    ({"config": {}}, "missing key 'state_dict'"),
    ({"config": {"num_heads": "four"}, "state_dict": {}}, "num_heads must be a whole number"),
    ({"config": {"colour": 1}, "state_dict": {}}, "unknown IMP config fields"),
    ({"config": {}, "state_dict": {"a": 1}}, "state_dict is not a mapping of names to tensors"),
])
def test_weights_file_errors_say_what_is_wrong(content, phrase, tmp_path):
    path = tmp_path / "w.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(ImpError, match=phrase) as info:
        load_model(path)
    assert "KeyError" not in str(info.value) and "UnpicklingError" not in str(info.value)


def test_a_planted_weights_file_is_refused_unexecuted(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"config": {}, "state_dict": Exploit()}, tmp_path / "evil.pt")
    with pytest.raises(ImpError, match="refused unread"):
        load_model(tmp_path / "evil.pt")
    assert not marker.exists()


# --- imp train on folders left by a failed run (item 8) --------------------------------------------


def test_train_on_a_cache_folder_of_other_settings_is_one_line(tmp_path, texture_dir):
    data = tmp_path / "data"
    data.mkdir()
    (data / "cache.json").write_text(json.dumps({"texture_dir": "/elsewhere", "max_keypoints": 2048,
                                                 "size": [640, 480], "extractor": "rootsift"}))
    result = run(["train", "--data", data, "--generate", "1", "--textures", texture_dir, "--out", tmp_path / "run",
                  "--steps", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    last = result.stderr.strip().splitlines()[-1]  # after the progress line
    assert last.startswith("Error: ") and "holds a cache built with" in last and f"delete {data}" in last


def test_train_resuming_a_run_of_another_network_is_one_line(tmp_path):
    from test_training import fake_pair

    from impcli.training.trainer import TrainConfig, Trainer

    def trainer(blocks: int) -> Trainer:
        cfg = TrainConfig(train_dir="unused", out_dir=str(tmp_path / "run"), steps=1, batch_size=1,
                          num_keypoints=128, min_keypoints=64, threads=1, warmup_steps=1,
                          model=IMPConfig(num_blocks=blocks))
        return Trainer(cfg, [fake_pair(n0=160, n1=150, matches=60)], log=lambda s: None)

    trainer(1).run()
    with pytest.raises(ImpError, match="checkpoint of another network"):
        trainer(2)
