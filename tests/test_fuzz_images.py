"""Fuzzing the image reader (`impcli.io.images.load_image`): random bytes, truncated and
damaged files, every mode and format we open, EXIF orientations, 1 x N sizes.

A file either loads as a correct grey image (right size, finite, in [0, 1]) or is refused
with one ImpError line.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from PIL import Image

from fuzzing import budget, result_or_imp_error
from impcli.io.images import MIN_SIDE, load_image

EXTENSIONS = [".jpg", ".jpeg", ".png", ".pgm", ".ppm", ".tif", ".tiff", ".webp", ".bmp", ".gif", ".jp2", ".txt", ""]

#: (Pillow mode, formats that can store it).
MODES = {
    "L": ["PNG", "JPEG", "TIFF", "BMP", "WEBP", "GIF", "PPM"],
    "RGB": ["PNG", "JPEG", "TIFF", "BMP", "WEBP", "PPM"],
    "RGBA": ["PNG", "TIFF", "WEBP"],
    "LA": ["PNG", "TIFF"],
    "P": ["PNG", "GIF", "BMP", "TIFF"],
    "1": ["PNG", "TIFF", "BMP"],
    "I;16": ["PNG", "TIFF", "PPM"],
    "CMYK": ["JPEG", "TIFF"],
    "I": ["TIFF"],
    "F": ["TIFF"],
}


def check_loaded(loaded, size: tuple[int, int], resize: int | None) -> None:
    """A correct load: the original size as displayed, a grey float image in [0, 1]."""
    assert loaded.original_size == size
    gray = loaded.gray
    assert gray.dtype == np.float32 and gray.ndim == 2
    assert np.all(np.isfinite(gray)) and gray.min() >= 0.0 and gray.max() <= 1.0
    if resize:
        assert max(gray.shape) <= max(resize, MIN_SIDE)
    assert min(gray.shape) >= MIN_SIDE


@st.composite
def images(draw, max_side: int = 40) -> tuple[bytes, str, tuple[int, int], int]:
    """An encoded image: (bytes, format, (width, height) as displayed, EXIF orientation)."""
    mode = draw(st.sampled_from(sorted(MODES)))
    fmt = draw(st.sampled_from(MODES[mode]))
    width = draw(st.integers(1, max_side))
    height = draw(st.integers(1, max_side))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if mode in ("I;16", "I"):
        pixels = rng.integers(0, 65536, (height, width)).astype(np.uint16 if mode == "I;16" else np.int32)
        image = Image.fromarray(pixels)  # uint16: I;16, int32: I
    elif mode == "F":
        image = Image.fromarray(rng.uniform(-5, 5, (height, width)).astype(np.float32))
    else:
        image = Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)).convert(mode)
    orientation = draw(st.integers(1, 8)) if fmt in ("JPEG", "PNG", "TIFF", "WEBP") else 1
    options = {}
    if orientation != 1:
        exif = Image.Exif()
        exif[0x0112] = orientation
        options["exif"] = exif.tobytes()
    buffer = io.BytesIO()
    image.save(buffer, fmt, **options)
    shown = (height, width) if orientation in (5, 6, 7, 8) else (width, height)
    return buffer.getvalue(), fmt, shown, orientation


def _write(tmp_path: Path, data: bytes, extension: str) -> Path:
    path = tmp_path / f"image{extension}"
    path.write_bytes(data)
    return path


@budget(ci=60, long=8_000)
@given(data=st.binary(max_size=2048), extension=st.sampled_from(EXTENSIONS))
@example(data=b"\x89PNG\r\n\x1a\n", extension=".png")
@example(data=b"\xff\xd8\xff", extension=".jpg")
@example(data=b"P5\n2 2\n255\n", extension=".pgm")
@example(data=b"P5\n99999 99999\n255\n", extension=".pgm")
def test_random_bytes_are_refused_or_read(tmp_path_factory, data, extension):
    path = _write(tmp_path_factory.mktemp("bytes"), data, extension)
    loaded, error = result_or_imp_error(lambda: load_image(path, resize=64))
    if error is None:
        check_loaded(loaded, loaded.original_size, 64)


@budget(ci=60, long=6_000)
@given(image=images(), extension=st.sampled_from(EXTENSIONS), resize=st.sampled_from([None, 0, 16, 1024]))
def test_every_mode_and_format_loads_at_its_displayed_size(tmp_path_factory, image, extension, resize):
    """Whatever the extension says: the content decides. Too small is the only refusal."""
    data, fmt, size, _ = image
    path = _write(tmp_path_factory.mktemp("valid"), data, extension)
    loaded, error = result_or_imp_error(lambda: load_image(path, resize=resize))
    if min(size) < MIN_SIDE:
        assert error is not None and "too small" in str(error)
    else:
        assert error is None, f"a valid {fmt} {size} was refused: {error}"
        check_loaded(loaded, size, resize)


@budget(ci=60, long=6_000)
@given(image=images(), cut=st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False))
def test_truncated_files_are_refused_or_read(tmp_path_factory, image, cut):
    data, _, size, _ = image
    path = _write(tmp_path_factory.mktemp("cut"), data[: int(len(data) * cut)], ".img")
    loaded, error = result_or_imp_error(lambda: load_image(path, resize=None))
    if error is None:
        check_loaded(loaded, size, None)


@budget(ci=60, long=6_000)
@given(image=images(), flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False), st.integers(1, 255)),
                                      min_size=1, max_size=8))
def test_damaged_bodies_are_refused_or_read(tmp_path_factory, image, flips):
    """A valid header with bytes changed after it: refused, or read as an image of some size."""
    body = bytearray(image[0])
    for where, xor in flips:
        at = 16 + int((len(body) - 16) * where)
        if at < len(body):
            body[at] ^= xor
    path = _write(tmp_path_factory.mktemp("damaged"), bytes(body), ".img")
    loaded, error = result_or_imp_error(lambda: load_image(path, resize=32, colour=True))
    if error is None:
        check_loaded(loaded, loaded.original_size, 32)
        if loaded.rgb is not None:
            assert loaded.rgb.shape[:2] == loaded.gray.shape and np.all(np.isfinite(loaded.rgb))


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "TIFF", "WEBP", "BMP", "GIF"])
def test_a_file_cut_at_every_length_is_refused_or_read(tmp_path, fmt):
    """Every prefix of a small file, not a sample of them."""
    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (9, 13, 3), dtype=np.uint8)).save(buffer, fmt)
    data = buffer.getvalue()
    path = tmp_path / "cut.img"
    for length in range(len(data) + 1):
        path.write_bytes(data[:length])
        loaded, error = result_or_imp_error(lambda: load_image(path, resize=None))
        if error is None:
            check_loaded(loaded, (13, 9), None)
    assert error is None  # the whole file reads


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_gives_the_displayed_size(tmp_path, orientation):
    exif = Image.Exif()
    exif[0x0112] = orientation
    path = tmp_path / "o.jpg"
    Image.new("RGB", (30, 12), (200, 10, 10)).save(path, exif=exif.tobytes())
    expected = (12, 30) if orientation >= 5 else (30, 12)
    assert load_image(path, resize=None).original_size == expected


def test_white_reads_as_one_not_more(tmp_path):
    """The luma weights sum to 1 + 1e-7 in float32; white read 1.0000001 (found by the long run)."""
    path = tmp_path / "white.png"
    Image.new("RGB", (8, 6), (255, 255, 255)).save(path)
    assert load_image(path, resize=None).gray.max() == 1.0
    assert load_image(np.ones((6, 8, 3), np.float32), resize=None).gray.max() == 1.0
