"""Large images: a pixel limit you can set, and JPEGs decoded at the working size (issue 19.7)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from impcli import ImpError
from impcli.cli.main import cli
from impcli.io.images import DEFAULT_MAX_PIXELS, load_image
from impcli.pipeline.options import MatcherOptions

DATA = Path(__file__).parent / "data"


def photo(width: int, height: int) -> np.ndarray:
    """A smooth colour image with texture at every scale (compresses well, has gradients)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 128 + 60 * np.sin(x / 37.0) * np.cos(y / 23.0) + 40 * np.sin((x + 2 * y) / 7.0)
    return np.clip(np.stack([base, 255 - base, base / 2 + 60], -1), 0, 255).astype(np.uint8)


def test_the_default_limit_is_pillows():
    assert DEFAULT_MAX_PIXELS == Image.MAX_IMAGE_PIXELS == MatcherOptions().max_pixels


def test_max_pixels_refuses_from_the_header_and_can_be_raised(tmp_path):
    path = tmp_path / "p.png"
    Image.fromarray(photo(400, 300)).save(path)
    with pytest.raises(ImpError, match=r"400x300 = 0.1 MP, over the limit of 0.1 MP \(raise it with --max-pixels\)"):
        load_image(path, max_pixels=100_000)
    assert load_image(path, max_pixels=120_000).original_size == (400, 300)
    assert load_image(path, max_pixels=None).original_size == (400, 300)
    with pytest.raises(ImpError, match="max_pixels must be a positive integer"):
        load_image(path, max_pixels=0)


def test_imp_match_takes_max_pixels(tmp_path):
    result = CliRunner().invoke(cli, ["match", str(DATA / "herzjesu_0.jpg"), str(DATA / "herzjesu_1.jpg"),
                                      "--max-pixels", "1000"])
    assert result.exit_code == 1 and "over the limit of 0.0 MP" in result.stderr
    assert "Traceback" not in result.output


def test_a_large_jpeg_is_decoded_reduced_with_the_scales_of_a_full_decode(tmp_path):
    path = tmp_path / "big.jpg"
    Image.fromarray(photo(2400, 1600)).save(path, quality=95)
    reduced = load_image(path, resize=600)
    assert reduced.original_size == (2400, 1600) and reduced.size == (600, 400)
    assert reduced.scale == (4.0, 4.0)
    # Against a full decode shrunk the usual way: the same image up to a grey level or so.
    full = load_image(path, resize=None)
    import cv2

    expected = cv2.resize(full.gray, (600, 400), interpolation=cv2.INTER_AREA)
    assert np.abs(reduced.gray - expected).mean() < 2 / 255


def test_exif_rotation_is_kept_with_a_reduced_decode(tmp_path):
    path = tmp_path / "rotated.jpg"
    image = Image.fromarray(photo(2000, 1000))
    exif = image.getexif()
    exif[0x0112] = 6  # displayed rotated by 90 degrees: 1000 x 2000
    image.save(path, exif=exif, quality=95)
    loaded = load_image(path, resize=500)
    assert loaded.original_size == (1000, 2000) and loaded.size == (250, 500)
    assert loaded.scale == (4.0, 4.0)


def test_images_under_twice_the_working_size_load_exactly_as_before(tmp_path):
    path = tmp_path / "mid.jpg"
    Image.fromarray(photo(1500, 1000)).save(path, quality=95)
    with Image.open(path) as image:
        rgb = np.asarray(image.convert("RGB"), np.float32) / 255.0
    import cv2

    gray = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    expected = cv2.resize(gray, (1024, 683), interpolation=cv2.INTER_AREA)
    assert np.array_equal(load_image(path, resize=1024).gray, expected)


def test_peak_memory_follows_the_working_size(tmp_path):
    # A 36 MP JPEG read at 640 px: a full decode to float RGB needs over 400 MB more.
    path = tmp_path / "huge.jpg"
    side = 6000
    small = photo(750, 750)
    Image.fromarray(small).resize((side, side), Image.BILINEAR).save(path, quality=85)
    code = ("import resource, sys; from impcli.io.images import load_image; "
            "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
            f"load_image({str(path)!r}, resize=640); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base)")
    grown_kb = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert grown_kb < 150_000, f"loading grew the peak RSS by {grown_kb} kB"
