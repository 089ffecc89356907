"""`imp batch`: pairs files, the HDF5 cache, failures, resuming after a kill, COLMAP export."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import DATA, FAST_OPTIONS
from impcli import ImpError
from impcli.batch import FeatureStore, MatchStore, pair_filename
from impcli.cli.main import cli
from impcli.features.base import Features
from impcli.io.pairs import read_pairs

ALL_MUTUAL = ["--match-threshold", "0"]
GT_LINE = (DATA / "pairs_with_gt.txt").read_text().strip().splitlines()[0]

HAVE_PYCOLMAP = importlib.util.find_spec("pycolmap") is not None


def run(args: list, **kwargs):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False, **kwargs)


@pytest.fixture(scope="module")
def scene(tmp_path_factory, herzjesu) -> Path:
    """Images: the Herz-Jesu pair, a copy of the first view in a subfolder, and a corrupt file.

    (herzjesu_1, sub/c.jpg) is a real two-view pair; a mirrored copy (as this was) has no
    epipolar geometry and is flagged degenerate, without F.
    """
    folder = tmp_path_factory.mktemp("scene")
    for path in herzjesu:
        shutil.copy(path, folder / path.name)
    (folder / "sub").mkdir()
    shutil.copy(herzjesu[0], folder / "sub" / "c.jpg")
    (folder / "corrupt.jpg").write_bytes(b"\xff\xd8 not really a jpeg" * 50)
    return folder


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, scene, random_weights):
    """One batch over two good pairs (one with pairs_with_gt intrinsics) and two bad ones."""
    folder = tmp_path_factory.mktemp("batch")
    pairs = folder / "pairs.txt"
    pairs.write_text("\n".join([
        "# a comment, then a blank line", "",
        GT_LINE,
        "herzjesu_1.jpg sub/c.jpg   # trailing comment",
        "herzjesu_0.jpg missing.jpg",
        "corrupt.jpg herzjesu_1.jpg",
        "herzjesu_0.jpg herzjesu_1.jpg",  # a repeat: matched once
    ]) + "\n")
    out = folder / "out"
    colmap = ["--colmap", out / "database.db"] if HAVE_PYCOLMAP else []
    result = run(["batch", pairs, "--images", scene, "--out", out, "--json-dir", out / "json", *colmap,
                  "--weights", random_weights, *FAST_OPTIONS, *ALL_MUTUAL])
    return result, pairs, out


def test_failed_pairs_are_recorded_and_the_batch_goes_on(first_run):
    result, _, out = first_run
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert "2 of 4 pairs failed" in result.stderr
    failed = read_pairs(out / "failures.txt")  # the log is itself a pairs file
    assert [e.names for e in failed] == [("herzjesu_0.jpg", "missing.jpg"), ("corrupt.jpg", "herzjesu_1.jpg")]
    lines = (out / "failures.txt").read_text().splitlines()
    assert "not found" in lines[0] and "corrupt.jpg" in lines[1]
    assert "pairs:  4 (2 matched, 0 already done, 2 failed)" in result.stdout


def test_hdf5_files_hold_features_and_matches(first_run, random_weights):
    _, _, out = first_run
    with h5py.File(out / "features.h5", "r") as f:
        names = sorted(str(g.attrs["name"]) for g in f.values() if g.attrs.get("complete"))
        assert names == ["herzjesu_0.jpg", "herzjesu_1.jpg", "sub/c.jpg"]  # '/' escaped, not a subgroup
        g = f["sub%2Fc.jpg"]
        assert g["keypoints"].shape[1] == 2 and g["descriptors"].shape == (128, len(g["keypoints"]))  # hloc: D x N
        assert list(g.attrs["image_size"]) == [640, 427]
    store = MatchStore(out / "matches.h5", json.loads(h5py.File(out / "matches.h5", "r").attrs["settings"]))
    assert sorted(store.pairs()) == [("herzjesu_0.jpg", "herzjesu_1.jpg"), ("herzjesu_1.jpg", "sub/c.jpg")]
    calibrated = store.read("herzjesu_0.jpg", "herzjesu_1.jpg")
    assert calibrated["E"] is not None and calibrated["R"].shape == (3, 3)
    np.testing.assert_allclose(calibrated["K0"][0, 0], 574.8916667)
    plain = store.read("herzjesu_1.jpg", "sub/c.jpg")
    assert plain["E"] is None and plain["K0"] is None
    assert len(plain["matches"]) == len(plain["scores"]) == len(plain["inliers"]) > 0
    assert plain["iterations"][0]["block"] == 1


def test_json_dir_has_one_result_per_pair(first_run):
    _, _, out = first_run
    files = sorted(p.name for p in (out / "json").iterdir())
    assert files == sorted([pair_filename("herzjesu_0.jpg", "herzjesu_1.jpg"), pair_filename("herzjesu_1.jpg", "sub/c.jpg")])
    data = json.loads((out / "json" / pair_filename("herzjesu_0.jpg", "herzjesu_1.jpg")).read_text())
    assert np.array(data["T_0to1"]).shape == (4, 4) and data["E"] is not None
    assert data["images"][1]["path"].endswith("herzjesu_1.jpg")


@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="pycolmap not installed")
def test_colmap_database_holds_cameras_images_keypoints_and_matches(first_run):
    _, _, out = first_run
    db = sqlite3.connect(out / "database.db")
    ids = dict(db.execute("SELECT name, image_id FROM images"))
    assert sorted(ids) == ["herzjesu_0.jpg", "herzjesu_1.jpg", "sub/c.jpg"]
    assert db.execute("SELECT COUNT(*) FROM cameras").fetchone()[0] == 3
    with h5py.File(out / "features.h5", "r") as f:
        for name in ids:
            rows, cols, blob = db.execute("SELECT rows, cols, data FROM keypoints WHERE image_id=?", (ids[name],)).fetchone()
            stored = np.frombuffer(blob, np.float32).reshape(rows, cols)
            ours = f[name.replace("/", "%2F")]["keypoints"][()]
            np.testing.assert_allclose(stored[:, :2], ours + 0.5)  # COLMAP's pixel centres
    # The calibrated camera came from the pairs_with_gt line, shifted to COLMAP's convention.
    params = db.execute("SELECT params FROM cameras WHERE camera_id="
                               "(SELECT camera_id FROM images WHERE name='herzjesu_0.jpg')").fetchone()[0]
    np.testing.assert_allclose(np.frombuffer(params, np.float64), [574.8916667, 576.3165625, 317.3104167, 210.4159521])
    with h5py.File(out / "matches.h5", "r") as f:
        g = f["herzjesu_1.jpg/sub%2Fc.jpg"]
        ours, inliers = g["matches"][()], g["inliers"][()].astype(bool)
    id0, id1 = ids["herzjesu_1.jpg"], ids["sub/c.jpg"]
    pair_id = min(id0, id1) * 2147483647 + max(id0, id1)
    rows, blob = db.execute("SELECT rows, data FROM matches WHERE pair_id=?", (pair_id,)).fetchone()
    stored = np.frombuffer(blob, np.uint32).reshape(rows, 2)
    expected = ours if id0 < id1 else ours[:, ::-1]
    np.testing.assert_array_equal(stored, expected)
    rows, config = db.execute("SELECT rows, config FROM two_view_geometries WHERE pair_id=?", (pair_id,)).fetchone()
    assert rows == inliers.sum() and config == 3  # UNCALIBRATED: no intrinsics for this pair
    assert db.execute("SELECT COUNT(*) FROM matches").fetchone()[0] == 2


def test_rerun_skips_finished_pairs_and_reuses_features(first_run, tmp_path, scene, random_weights):
    _, pairs, out = first_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    result = run(["batch", pairs, "--images", scene, "--out", copy, "--weights", random_weights,
                  *FAST_OPTIONS, *ALL_MUTUAL])
    assert result.exit_code == 2
    assert "pairs:  4 (0 matched, 2 already done, 2 failed)" in result.stdout
    assert "images: 5 (3 cached, 0 extracted, 2 failed)" in result.stdout


def test_other_settings_refuse_to_mix_with_earlier_results(first_run, tmp_path, scene, random_weights):
    _, pairs, out = first_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    result = run(["batch", pairs, "--images", scene, "--out", copy, "--weights", random_weights,
                  "--max-keypoints", "128", "--resize", "320"])
    assert result.exit_code == 1 and "other settings" in result.stderr and "max_keypoints" in result.stderr


@pytest.mark.parametrize("line, expected", [
    ("a.jpg", "expected 2 columns"),
    ("a.jpg b.jpg 0 0 " + " ".join(["x"] * 34), "'x' is not a number"),
    ("a.jpg b.jpg 0 0 " + " ".join(["0"] * 34), "K[2, 2]"),
])
def test_malformed_pairs_line_is_an_error_naming_the_line(line, expected, tmp_path, scene, random_weights):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"# header\nherzjesu_0.jpg herzjesu_1.jpg\n{line}\n")
    result = run(["batch", pairs, "--images", scene, "--out", tmp_path / "out", "--weights", random_weights])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.stderr.startswith(f"Error: {pairs}:3: ") and expected in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()  # nothing started


def test_pairs_parser_reads_both_layouts():
    entries = read_pairs(DATA / "pairs_with_gt.txt")
    assert entries[0].names == ("herzjesu_0.jpg", "herzjesu_1.jpg")
    assert entries[0].K0.shape == (3, 3) and entries[0].T_0to1[3, 3] == 1.0


def test_an_interrupted_group_counts_as_missing_and_is_rewritten(tmp_path):
    store = FeatureStore(tmp_path / "features.h5", {"features": "rootsift"})
    feats = Features(np.zeros((3, 2), np.float32), np.ones(3, np.float32), np.zeros((3, 128), np.float32), (64, 48))
    with h5py.File(store.path, "a") as f:  # what a kill during a write leaves behind
        f.create_group("a.jpg").create_dataset("keypoints", data=np.zeros((1, 2)))
    assert "a.jpg" not in store
    with pytest.raises(ImpError):
        store.read("a.jpg")
    store.write("a.jpg", feats)
    assert "a.jpg" in store and len(store.read("a.jpg")) == 3
    with pytest.raises(ImpError, match="other settings"):
        FeatureStore(store.path, {"features": "superpoint"})


def test_sigkill_mid_batch_leaves_valid_files_and_a_rerun_finishes_the_rest(tmp_path, scene, random_weights):
    names = ["herzjesu_0.jpg", "herzjesu_1.jpg", "sub/c.jpg"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names for b in names if a != b))  # 6 pairs
    out, json_dir = tmp_path / "out", tmp_path / "json"
    args = ["batch", pairs, "--images", scene, "--out", out, "--json-dir", json_dir, "--weights", random_weights,
            *FAST_OPTIONS, *ALL_MUTUAL, "--quiet"]
    child = subprocess.Popen([sys.executable, "-c", "from impcli.cli.main import cli; cli()", *map(str, args)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while not (json_dir.is_dir() and len(list(json_dir.glob("*.json"))) >= 2):
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, "the batch made no progress"
            time.sleep(0.02)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL

    # Through the stores, which count each group once (hloc's soft links reach some twice).
    assert sorted(FeatureStore.open(out / "features.h5").names()) == sorted(names)
    done = len(MatchStore.open(out / "matches.h5").pairs())
    assert 2 <= done < 6, f"{done} pairs were finished before the kill"
    finished = {p.name: p.stat().st_mtime_ns for p in json_dir.glob("*.json")}

    result = run(args[:-1])
    assert result.exit_code == 0, result.output
    assert f"pairs:  6 ({6 - done} matched, {done} already done, 0 failed)" in result.stdout
    assert "images: 3 (3 cached, 0 extracted, 0 failed)" in result.stdout
    assert len(list(json_dir.glob("*.json"))) == 6
    for name, mtime in finished.items():  # finished pairs were not redone
        assert (json_dir / name).stat().st_mtime_ns == mtime


def test_one_parser_for_batch_and_eval(tmp_path):
    """batch reads what eval reads (homography lines too); only eval insists on upright pairs."""
    from impcli.evaluation.pairs import read_pairs as read_eval_pairs

    fields = GT_LINE.split()
    rotated = " ".join(fields[:2] + ["1", "0"] + fields[4:])
    path = tmp_path / "pairs.txt"
    path.write_text(rotated + "\n")
    (entry,) = read_pairs(path)
    assert entry.rotations == (1, 0) and entry.K0 is not None and entry.T_0to1 is not None
    with pytest.raises(ImpError, match="rot0 = 1 is not supported"):
        read_eval_pairs(path)

    path.write_text("a.png b.png 2 0 0 0 2 0 0 0 1\n")
    (entry,) = read_pairs(path)
    assert np.allclose(entry.H, np.diag([2.0, 2.0, 1.0])) and entry.K0 is None
    assert read_eval_pairs(path).kind == "homography"

    path.write_text(" ".join(fields[:2] + ["0.5", "0"] + fields[4:]) + "\n")
    with pytest.raises(ImpError, match="rot0 must be an integer"):
        read_pairs(path)


# --- names that do not fit a file system, names outside --images, two runs at once -------------

# Two 16-character Japanese names: 144 bytes each once escaped, too long together for one file name.
JAPANESE = ("東京駅丸の内駅舎の夜景写真その一", "東京駅丸の内駅舎の夜景写真その二")


def _named_scene(folder: Path, herzjesu, names) -> Path:
    for source, name in zip(herzjesu, names):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, folder / name)
    return folder


def test_pair_file_names_fit_every_file_system():
    assert [len(name) for name in JAPANESE] == [16, 16]
    assert pair_filename("a.jpg", "sub/b.jpg") == "a.jpg+sub%2Fb.jpg.json"  # short names are kept as they were
    long0, long1 = "d" * 150 + "/x.jpg", "e" * 150 + ".jpg"
    for names in [JAPANESE, (long0, long1), ("CON.jpg", "b.jpg"), ("nul", "b.jpg")]:
        name = pair_filename(*names)
        assert len(name.encode("utf-8")) <= 200 and name.endswith(".json")
        assert set(name) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-~%+=")
        assert name == pair_filename(*names)  # stable between runs
        assert name.split(".")[0].split("+")[0].upper() not in {"CON", "NUL"}
    assert pair_filename(long0, long1) != pair_filename(long0, long1 + "x")  # the hash tells them apart
    assert pair_filename(*JAPANESE) != pair_filename(*JAPANESE[::-1])


@pytest.mark.parametrize("names", [JAPANESE, ("d" * 120 + "/" + "f" * 120 + ".jpg", "e" * 240 + ".jpg")],
                         ids=["japanese", "long"])
def test_long_or_non_ascii_names_run_and_resume(names, tmp_path, herzjesu, random_weights):
    images = _named_scene(tmp_path / "images", herzjesu, names)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n{names[1]} {names[0]}\n", encoding="utf-8")
    out, json_dir = tmp_path / "out", tmp_path / "json"
    args = ["batch", pairs, "--images", images, "--out", out, "--json-dir", json_dir, "--weights", random_weights,
            *FAST_OPTIONS, *ALL_MUTUAL]
    result = run(args)
    assert result.exit_code == 0, result.output
    assert "pairs:  2 (2 matched, 0 already done, 0 failed)" in result.stdout
    files = sorted(json_dir.iterdir())
    assert len(files) == 2 and all(len(p.name.encode()) <= 200 for p in files)
    data = json.loads((json_dir / pair_filename(*names)).read_text(encoding="utf-8"))
    assert [image["name"] for image in data["images"]] == list(names)  # the full names are inside
    written = {p.name: p.stat().st_mtime_ns for p in files}

    again = run(args)
    assert again.exit_code == 0 and "pairs:  2 (0 matched, 2 already done, 0 failed)" in again.stdout
    assert {p.name: p.stat().st_mtime_ns for p in json_dir.iterdir()} == written


def test_a_pair_whose_output_cannot_be_written_is_a_failure_and_the_batch_goes_on(tmp_path, scene, random_weights):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("herzjesu_0.jpg herzjesu_1.jpg\nherzjesu_1.jpg sub/c.jpg\n")
    json_dir = tmp_path / "json"
    (json_dir / pair_filename("herzjesu_0.jpg", "herzjesu_1.jpg")).mkdir(parents=True)  # blocks the JSON file
    args = ["batch", pairs, "--images", scene, "--out", tmp_path / "out", "--json-dir", json_dir,
            "--weights", random_weights, *FAST_OPTIONS, *ALL_MUTUAL]
    result = run(args)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "1 of 2 pairs failed" in result.stderr
    (line,) = (tmp_path / "out" / "failures.txt").read_text().splitlines()
    assert line.startswith("herzjesu_0.jpg herzjesu_1.jpg  # ") and "directory" in line.lower()
    assert (json_dir / pair_filename("herzjesu_1.jpg", "sub/c.jpg")).is_file()  # the next pair ran

    (json_dir / pair_filename("herzjesu_0.jpg", "herzjesu_1.jpg")).rmdir()
    again = run(args)
    assert again.exit_code == 0, again.output  # the rerun writes the missing JSON from the stores
    assert (json_dir / pair_filename("herzjesu_0.jpg", "herzjesu_1.jpg")).is_file()


def test_names_outside_the_image_folder_are_refused_with_their_own_reason(tmp_path, herzjesu, random_weights):
    images = _named_scene(tmp_path / "images", herzjesu, ["a.jpg", "b.jpg"])
    secret = tmp_path / "secret.jpg"
    shutil.copy(herzjesu[0], secret)  # a readable image, outside the folder
    (images / "link.jpg").symlink_to(secret)
    (images / "corrupt.jpg").write_bytes(b"not an image" * 20)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("\n".join([
        "a.jpg ../secret.jpg", f"{secret} a.jpg", "link.jpg a.jpg", "a.jpg missing.jpg", "corrupt.jpg a.jpg",
        "a.jpg b.jpg",
    ]) + "\n")
    out = tmp_path / "out"
    result = run(["batch", pairs, "--images", images, "--out", out, "--weights", random_weights,
                  *FAST_OPTIONS, *ALL_MUTUAL])
    assert result.exit_code == 2 and "5 of 6 pairs failed" in result.stderr
    reasons = [line.split("  # ", 1)[1] for line in (out / "failures.txt").read_text().splitlines()]
    assert [r.startswith("outside the image folder") for r in reasons] == [True, True, True, False, False]
    assert "absolute" in reasons[1] and "links to" in reasons[2]
    assert "not found" in reasons[3] and "corrupt" in reasons[4]
    with h5py.File(out / "features.h5", "r") as f:
        assert sorted(str(g.attrs["name"]) for g in f.values()) == ["a.jpg", "b.jpg"]  # nothing outside was read


HOLD_LOCK = """
import sys, time
from impcli.batch import output_lock
with output_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(120)
"""


def test_a_second_batch_on_the_same_output_folder_exits_naming_the_first(tmp_path, scene, random_weights):
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        pairs = tmp_path / "pairs.txt"
        pairs.write_text("herzjesu_0.jpg herzjesu_1.jpg\n")
        (out / "failures.txt").write_text("the first run's log\n")
        args = ["batch", pairs, "--images", scene, "--out", out, "--weights", random_weights, *FAST_OPTIONS]
        result = run(args)
        assert result.exit_code == 1 and "Traceback" not in result.output
        assert result.stderr.startswith("Error: ") and f"process {holder.pid}" in result.stderr
        assert (out / "failures.txt").read_text() == "the first run's log\n"  # left alone
        assert not (out / "matches.h5").exists()
    finally:
        holder.kill()  # SIGKILL: the kernel drops the lock with the process
        holder.wait(timeout=30)
    result = run(args)
    assert result.exit_code == 0, result.output
