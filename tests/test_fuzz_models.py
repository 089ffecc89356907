"""Fuzzing the reader of COLMAP models (`imp viz MODEL`, `imp reconstruct --reference MODEL`):
a small binary model with one of its files cut short, changed or replaced by random bytes.

pycolmap's own reader loops forever on some truncated files; `read_model` must give one
ImpError line instead (or the model, when the damage left it readable).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fuzzing import budget, result_or_imp_error

pycolmap = pytest.importorskip("pycolmap")

from impcli.reconstruction import mapping  # noqa: E402 - after the skip
from impcli.reconstruction.mapping import read_model  # noqa: E402

FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    """Two images of one camera and a point seen in both, written as COLMAP writes a model."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=100, height=80, params=[50, 50, 50, 40])
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    for i in (1, 2):
        image = pycolmap.Image(name=f"im{i}.jpg", camera_id=1, image_id=i)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([10.0 + i, 20.0])),
                                               pycolmap.Point2D(np.array([30.0, 40.0]))])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([0.1 * i, 0, 0])))
    point = rec.add_point3D(np.array([0.0, 0, 5]), pycolmap.Track(), np.zeros(3, np.uint8))
    for i in (1, 2):
        rec.add_observation(point, pycolmap.TrackElement(i, 0))
    folder = tmp_path_factory.mktemp("model")
    rec.write_binary(str(folder))
    return folder


@pytest.fixture()
def quick_check(monkeypatch):
    """A short time limit for the read check: the model here reads in well under a second."""
    monkeypatch.setattr(mapping, "_READ_CHECK_S", 6.0)


def _copy(model: Path, target: Path) -> Path:
    shutil.copytree(model, target)
    return target


def test_the_model_reads(model, quick_check):
    assert read_model(model).num_images() == 2


def test_an_empty_points_file_is_refused_not_a_hang(model, tmp_path, quick_check):
    """pycolmap alone never returns from this folder."""
    folder = _copy(model, tmp_path / "m")
    (folder / "points3D.bin").write_bytes(b"")
    _, error = result_or_imp_error(lambda: read_model(folder))
    assert error is not None and "still running" in str(error)


@budget(ci=2, long=60)
@given(name=st.sampled_from(FILES), cut=st.one_of(st.none(), st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)),
       noise=st.one_of(st.none(), st.binary(max_size=64)))
def test_damaged_models_are_refused_or_read(model, tmp_path_factory, quick_check, name, cut, noise):
    folder = _copy(model, tmp_path_factory.mktemp("damaged") / "m")
    data = (folder / name).read_bytes()
    (folder / name).write_bytes(noise if noise is not None else data[: int(len(data) * (1.0 if cut is None else cut))])
    rec, error = result_or_imp_error(lambda: read_model(folder))
    if error is None:
        assert rec.num_images() <= 2
