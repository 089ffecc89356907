"""Camera priors of a reconstruction: known intrinsics, EXIF focal length, sharing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from impcli import ImpError
from impcli.reconstruction.cameras import camera_priors, exif_focal_pixels, read_intrinsics_file, shares_camera


def _jpeg(path, size=(600, 400), focal35=None, orientation=None):
    exif = Image.Exif()
    if focal35 is not None:
        exif[0xA405] = focal35  # FocalLengthIn35mmFilm
    if orientation is not None:
        exif[0x0112] = orientation
    Image.new("RGB", size, (90, 120, 150)).save(path, exif=exif.tobytes())
    return path


def test_exif_35mm_focal_in_pixels(tmp_path):
    # 50 mm on a 43.27 mm frame diagonal, over a 721 px image diagonal.
    path = _jpeg(tmp_path / "a.jpg", focal35=50)
    assert exif_focal_pixels(path) == pytest.approx(50 / math.hypot(36, 24) * math.hypot(600, 400))
    assert exif_focal_pixels(_jpeg(tmp_path / "b.jpg")) is None
    (tmp_path / "c.jpg").write_bytes(b"not an image")
    assert exif_focal_pixels(tmp_path / "c.jpg") is None


def test_priors_known_then_exif_then_none(tmp_path):
    _jpeg(tmp_path / "exif.jpg", focal35=28)
    _jpeg(tmp_path / "plain.jpg")
    _jpeg(tmp_path / "turned.jpg", orientation=6)  # rotated 90 degrees by its EXIF: 400 x 600
    K = np.array([[500.0, 0, 299.5], [0, 500.0, 199.5], [0, 0, 1]])
    priors = camera_priors(tmp_path, ["exif.jpg", "plain.jpg", "turned.jpg"], known={"plain.jpg": K})
    assert priors["plain.jpg"].source == "known" and priors["plain.jpg"].fixed
    assert priors["exif.jpg"].source == "exif" and priors["exif.jpg"].K[0, 2] == pytest.approx(299.5)
    assert priors["turned.jpg"].source == "default" and priors["turned.jpg"].size == (400, 600)
    assert camera_priors(tmp_path, ["exif.jpg"], use_exif=False)["exif.jpg"].source == "default"


def test_sharing(tmp_path):
    _jpeg(tmp_path / "a.jpg")
    _jpeg(tmp_path / "b.jpg")
    _jpeg(tmp_path / "c.jpg", focal35=35)
    _jpeg(tmp_path / "small.jpg", size=(300, 200))
    same = camera_priors(tmp_path, ["a.jpg", "b.jpg"])
    assert shares_camera("auto", same) and shares_camera("shared", same) and not shares_camera("per-image", same)
    assert not shares_camera("auto", camera_priors(tmp_path, ["a.jpg", "c.jpg"]))  # another focal prior
    with pytest.raises(ImpError, match="one size"):
        shares_camera("shared", camera_priors(tmp_path, ["a.jpg", "small.jpg"]))
    with pytest.raises(ImpError, match="camera mode"):
        shares_camera("rig", same)


def test_intrinsics_file(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text("# name fx fy cx cy\na.jpg 500 510 300 200\nb.jpg 1 1 0 0 " + "0 " * 12 + "\n")
    K = read_intrinsics_file(path)
    np.testing.assert_allclose(K["a.jpg"], [[500, 0, 300], [0, 510, 200], [0, 0, 1]])
    assert set(K) == {"a.jpg", "b.jpg"}
    path.write_text("a.jpg 500 510\n")
    with pytest.raises(ImpError, match="line 1: expected 'name fx fy cx cy'"):
        read_intrinsics_file(path)
    with pytest.raises(ImpError, match="not found"):
        read_intrinsics_file(tmp_path / "missing.txt")
