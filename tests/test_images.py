"""Image loading: formats, bit depths, EXIF orientation, resizing and every kind of bad input."""

from __future__ import annotations

import struct
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageFile

from impcli import ImpError
from impcli.io.images import LoadedImage, load_image

DATA = Path(__file__).parent / "data"
LUMA = np.array([0.299, 0.587, 0.114])


def smooth_rgb(h: int = 48, w: int = 64) -> np.ndarray:
    """A smooth colour image: JPEG and WebP reproduce it closely."""
    y, x = np.mgrid[0:h, 0:w]
    r = 255 * x / (w - 1)
    g = 255 * y / (h - 1)
    b = 127 + 100 * np.sin(x / 9.0) * np.cos(y / 7.0)
    return np.stack([r, g, b], axis=2).round().astype(np.uint8)


def expected_gray(rgb: np.ndarray) -> np.ndarray:
    return (rgb.astype(np.float64) / 255.0) @ LUMA


def png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG that claims a size but holds no pixel data: enough to trip the size check."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


# --- formats and bit depths ------------------------------------------------------------------

LOSSLESS = [
    ("png", "RGB", {}),
    ("png", "L", {}),
    ("pgm", "L", {}),
    ("ppm", "RGB", {}),
    ("tiff", "RGB", {}),
    ("tiff", "L", {}),
    ("webp", "RGB", {"lossless": True}),
    ("bmp", "RGB", {}),
]


@pytest.mark.parametrize("ext, mode, options", LOSSLESS)
def test_lossless_formats_load_exactly(tmp_path: Path, ext: str, mode: str, options: dict) -> None:
    rgb = smooth_rgb()
    image = Image.fromarray(rgb).convert(mode)
    path = tmp_path / f"img.{ext}"
    image.save(path, **options)
    loaded = load_image(path, resize=None)
    truth = np.asarray(image, np.float64) / 255.0
    if truth.ndim == 3:
        truth = truth @ LUMA
    assert loaded.gray.dtype == np.float32
    assert loaded.size == loaded.original_size == (64, 48)
    assert loaded.scale == (1.0, 1.0)
    assert loaded.path == str(path)
    np.testing.assert_allclose(loaded.gray, truth, atol=1e-5)


@pytest.mark.parametrize("ext", ["jpg", "webp"])
def test_lossy_formats_load_closely(tmp_path: Path, ext: str) -> None:
    rgb = smooth_rgb()
    path = tmp_path / f"img.{ext}"
    Image.fromarray(rgb).save(path, quality=95)
    loaded = load_image(path)
    assert loaded.size == (64, 48)
    assert np.abs(loaded.gray - expected_gray(rgb)).mean() < 0.02


def test_rgba_drops_alpha(tmp_path: Path) -> None:
    rgb = smooth_rgb()
    alpha = np.zeros(rgb.shape[:2], np.uint8)
    alpha[:, 32:] = 255
    path = tmp_path / "rgba.png"
    Image.fromarray(np.dstack([rgb, alpha])).save(path)
    np.testing.assert_allclose(load_image(path).gray, expected_gray(rgb), atol=1e-5)


def test_palette_with_transparency_loads_without_warnings(tmp_path: Path) -> None:
    image = Image.fromarray(smooth_rgb()).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    image.info["transparency"] = 0
    path = tmp_path / "palette.png"
    image.save(path, transparency=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_image(path)
    assert loaded.size == (64, 48)
    assert 0.0 <= loaded.gray.min() and loaded.gray.max() <= 1.0


@pytest.mark.parametrize("ext", ["png", "tiff", "pgm"])
def test_16_bit_grey_keeps_its_precision(tmp_path: Path, ext: str) -> None:
    ramp = np.linspace(0, 65535, 40 * 50).round().astype(np.uint16).reshape(40, 50)
    path = tmp_path / f"deep.{ext}"
    Image.fromarray(ramp).save(path)
    loaded = load_image(path)
    np.testing.assert_allclose(loaded.gray, ramp / 65535.0, atol=1e-6)
    # Far more grey levels than 8 bits could hold: the data was not squeezed through uint8.
    assert len(np.unique(loaded.gray)) > 1000


def test_16_bit_rgb_png_is_scaled_to_unit_range(tmp_path: Path) -> None:
    rgb16 = np.full((20, 30, 3), 40000, np.uint16)
    path = tmp_path / "rgb48.png"
    cv2.imwrite(str(path), rgb16)
    loaded = load_image(path)
    np.testing.assert_allclose(loaded.gray, 40000 / 65535, atol=1 / 255)


# --- arrays ----------------------------------------------------------------------------------


def test_arrays_of_each_type_and_shape() -> None:
    rgb = smooth_rgb()
    grey = expected_gray(rgb)
    np.testing.assert_allclose(load_image(rgb).gray, grey, atol=1e-5)
    np.testing.assert_allclose(load_image(np.dstack([rgb, np.zeros_like(rgb[..., :1])])).gray, grey, atol=1e-5)
    np.testing.assert_allclose(load_image(rgb[:, :, 1]).gray, rgb[:, :, 1] / 255.0, atol=1e-6)
    np.testing.assert_allclose(load_image(rgb[:, :, 1:2]).gray, rgb[:, :, 1] / 255.0, atol=1e-6)
    deep = (rgb[:, :, 0].astype(np.uint16) * 257).astype(np.uint16)
    np.testing.assert_allclose(load_image(deep).gray, deep / 65535.0, atol=1e-6)
    unit = np.random.default_rng(0).random((30, 40))
    np.testing.assert_allclose(load_image(unit).gray, unit, atol=1e-6)
    assert load_image(unit).path is None


def test_float_array_outside_unit_range_is_stretched() -> None:
    values = np.array([[0.0, 127.5], [255.0, 255.0]], np.float32)
    np.testing.assert_allclose(load_image(values).gray, [[0.0, 0.5], [1.0, 1.0]], atol=1e-6)


@pytest.mark.parametrize(
    "array",
    [
        np.zeros((10, 10, 2), np.uint8),
        np.zeros((2, 10, 10, 3), np.uint8),
        np.zeros((0, 10), np.uint8),
        np.full((10, 10), np.nan, np.float32),
        np.zeros((10, 10), np.complex64),
    ],
    ids=["two-channels", "4d", "empty", "nan", "complex"],
)
def test_unusable_arrays_raise(array: np.ndarray) -> None:
    with pytest.raises(ImpError):
        load_image(array)


def test_other_source_types_raise() -> None:
    with pytest.raises(ImpError, match="path or a numpy array"):
        load_image([[0, 1], [1, 0]])  # type: ignore[arg-type]


# --- EXIF orientation ------------------------------------------------------------------------


@pytest.mark.parametrize("orientation, rotations", [(6, -1), (8, 1)])
def test_exif_orientation_is_applied(tmp_path: Path, orientation: int, rotations: int) -> None:
    # Stored 60 wide, 40 high, with a bright block in the top-left corner.
    stored = np.full((40, 60), 30, np.uint8)
    stored[:12, :16] = 230
    exif = Image.Exif()
    exif[0x0112] = orientation
    path = tmp_path / f"rotated{orientation}.jpg"
    Image.fromarray(stored).save(path, quality=95, exif=exif)

    loaded = load_image(path)
    assert loaded.original_size == (40, 60)  # displayed: portrait
    shown = np.rot90(stored, k=rotations) / 255.0  # 6: 90 deg clockwise, 8: counter-clockwise
    assert loaded.gray.shape == shown.shape
    assert np.abs(loaded.gray - shown).mean() < 0.02
    # The block moved to the corner a viewer shows it in.
    bright = np.argwhere(loaded.gray > 0.5).mean(axis=0)
    expected_corner = np.argwhere(shown > 0.5).mean(axis=0)
    np.testing.assert_allclose(bright, expected_corner, atol=1.0)


def test_exif_orientation_and_resize_use_the_displayed_size(tmp_path: Path) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.jpg"
    Image.fromarray(np.zeros((100, 200), np.uint8)).save(path, exif=exif)
    loaded = load_image(path, resize=50)
    assert loaded.original_size == (100, 200)
    assert loaded.size == (25, 50)
    assert loaded.scale == (4.0, 4.0)


# --- resizing and coordinates ----------------------------------------------------------------


def test_resize_shrinks_long_side_keeping_aspect() -> None:
    loaded = load_image(np.zeros((300, 800), np.uint8), resize=200)
    assert loaded.size == (200, 75)
    assert loaded.original_size == (800, 300)
    assert loaded.scale == (4.0, 4.0)
    portrait = load_image(np.zeros((1000, 250), np.uint8), resize=100)
    assert portrait.size == (25, 100)


def test_resize_never_upscales() -> None:
    loaded = load_image(np.zeros((50, 100), np.uint8), resize=1024)
    assert loaded.size == loaded.original_size == (100, 50)
    assert loaded.scale == (1.0, 1.0)


@pytest.mark.parametrize("resize", [None, 0])
def test_no_resize(resize: int | None) -> None:
    loaded = load_image(np.zeros((1100, 2100), np.uint8), resize=resize)
    assert loaded.size == (2100, 1100)


@pytest.mark.parametrize("resize", [-5, 2.5, True])
def test_bad_resize_values_raise(resize: object) -> None:
    with pytest.raises(ImpError, match="resize"):
        load_image(np.zeros((10, 10), np.uint8), resize=resize)  # type: ignore[arg-type]


def test_resize_uses_area_averaging() -> None:
    checker = np.indices((64, 64)).sum(axis=0) % 2 * 255  # finest possible pattern
    loaded = load_image(checker.astype(np.uint8), resize=32)
    # Nearest or bilinear sampling would keep black/white; area averaging gives mid grey.
    np.testing.assert_allclose(loaded.gray, 0.5, atol=1e-6)


def test_scale_is_exact_per_axis_for_rounded_sizes() -> None:
    loaded = load_image(np.zeros((683, 1024), np.uint8), resize=640)
    assert loaded.size == (640, 427)
    assert loaded.scale == (1024 / 640, 683 / 427)


def test_to_original_follows_pixel_centres() -> None:
    image = LoadedImage(np.zeros((50, 100), np.float32), (2.0, 2.0), (200, 100))
    xy = np.array([[0.0, 0.0], [-0.5, -0.5], [99.5, 49.5], [10.0, 20.0]], np.float32)
    np.testing.assert_allclose(image.to_original(xy), [[0.5, 0.5], [-0.5, -0.5], [199.5, 99.5], [20.5, 40.5]])


def test_resized_content_lines_up_with_the_original() -> None:
    # A bright square; its centroid must map back to the same original position.
    original = np.zeros((240, 320), np.float32)
    original[100:140, 60:100] = 1.0
    loaded = load_image(original, resize=80)
    y, x = np.nonzero(loaded.gray > 0)
    weights = loaded.gray[y, x]
    centroid = np.array([[np.average(x, weights=weights), np.average(y, weights=weights)]], np.float32)
    np.testing.assert_allclose(loaded.to_original(centroid), [[79.5, 119.5]], atol=0.05)



# --- colour ----------------------------------------------------------------------------------


def test_colour_is_kept_only_when_asked_and_matches_the_grey_image(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rgb8 = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    path = tmp_path / "colour.png"
    Image.fromarray(rgb8).save(path)
    assert load_image(path, resize=200).rgb is None, "grey-only callers pay for no colour copy"
    loaded = load_image(path, resize=200, colour=True)
    assert loaded.rgb is not None and loaded.rgb.dtype == np.float32
    assert loaded.rgb.shape == (*loaded.gray.shape, 3) == (150, 200, 3)
    # The colour copy is the same resized image: its luma is the grey one (resized in another order).
    luma = loaded.rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    np.testing.assert_allclose(luma, loaded.gray, atol=2.5 / 255)
    # At the working size already: the pixels themselves.
    full = load_image(path, resize=None, colour=True)
    np.testing.assert_allclose(full.rgb, rgb8 / 255.0, atol=1e-6)


def test_grey_sources_have_no_colour_and_alpha_is_dropped(tmp_path: Path) -> None:
    grey = np.full((40, 50), 128, np.uint8)
    Image.fromarray(grey).save(tmp_path / "grey.png")
    assert load_image(tmp_path / "grey.png", colour=True).rgb is None
    assert load_image(grey, colour=True).rgb is None
    rgba = np.zeros((40, 50, 4), np.uint16)
    rgba[..., 0], rgba[..., 3] = 65535, 0
    loaded = load_image(rgba, colour=True)
    np.testing.assert_allclose(loaded.rgb[..., 0], 1.0)
    np.testing.assert_allclose(loaded.rgb[..., 1:], 0.0)
    floats = np.zeros((40, 50, 3), np.float64)
    floats[..., 2] = 10.0  # outside [0, 1]: stretched, as for grey
    np.testing.assert_allclose(load_image(floats, colour=True).rgb[..., 2], 1.0)


def test_colour_of_a_large_jpeg_decoded_at_reduced_size(tmp_path: Path) -> None:
    rgb8 = np.zeros((1200, 1600, 3), np.uint8)
    rgb8[:, :800, 0] = 255  # left half red, right half blue
    rgb8[:, 800:, 2] = 255
    path = tmp_path / "large.jpg"
    Image.fromarray(rgb8).save(path, quality=95)
    loaded = load_image(path, resize=200, colour=True)
    assert loaded.rgb.shape == (150, 200, 3) and loaded.original_size == (1600, 1200)
    assert loaded.rgb[:, :90, 0].mean() > 0.9 and loaded.rgb[:, :90, 2].mean() < 0.1
    assert loaded.rgb[:, 110:, 2].mean() > 0.9 and loaded.rgb[:, 110:, 0].mean() < 0.1


# --- bad input -------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ImpError, match="not found"):
        load_image(tmp_path / "nope.jpg")


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(ImpError, match="directory"):
        load_image(tmp_path)


def test_zero_byte_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.png"
    path.touch()
    with pytest.raises(ImpError, match="empty"):
        load_image(path)


def test_truncated_jpeg(tmp_path: Path) -> None:
    data = (DATA / "herzjesu_0.jpg").read_bytes()
    path = tmp_path / "truncated.jpg"
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ImpError, match="truncated"):
        load_image(path)


def test_truncated_jpeg_fails_even_if_pillow_was_told_to_accept_it(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)
    data = (DATA / "herzjesu_0.jpg").read_bytes()
    path = tmp_path / "truncated.jpg"
    path.write_bytes(data[:-100])
    with pytest.raises(ImpError):
        load_image(path)
    assert ImageFile.LOAD_TRUNCATED_IMAGES is True  # the caller's setting is restored


def test_truncated_png(tmp_path: Path) -> None:
    source = tmp_path / "full.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (64, 64), np.uint8)).save(source)
    path = tmp_path / "truncated.png"
    path.write_bytes(source.read_bytes()[:-300])
    with pytest.raises(ImpError):
        load_image(path)


@pytest.mark.parametrize("name", ["noise.jpg", "noise.bin"])
def test_random_bytes(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(2).integers(0, 256, 4096, np.uint8).tobytes())
    with pytest.raises(ImpError, match="unknown or corrupt"):
        load_image(path)


def test_text_file_named_like_an_image(tmp_path: Path) -> None:
    path = tmp_path / "notes.png"
    path.write_text("not an image\n")
    with pytest.raises(ImpError):
        load_image(path)


@pytest.mark.parametrize("shape", [(1, 1), (1, 50), (50, 1)])
def test_too_small_images(tmp_path: Path, shape: tuple[int, int]) -> None:
    path = tmp_path / "tiny.png"
    Image.fromarray(np.zeros(shape, np.uint8)).save(path)
    with pytest.raises(ImpError, match="too small"):
        load_image(path)
    with pytest.raises(ImpError, match="too small"):
        load_image(np.zeros(shape, np.uint8))


def test_small_images_load(tmp_path: Path) -> None:
    path = tmp_path / "small.png"
    Image.fromarray(np.full((8, 8), 99, np.uint8)).save(path)
    assert load_image(path).size == (8, 8)
    assert load_image(np.zeros((2, 2), np.uint8)).size == (2, 2)


@pytest.mark.parametrize("side", [10_000, 20_000], ids=["above-limit", "twice-the-limit"])
def test_decompression_bomb(tmp_path: Path, side: int) -> None:
    # Pillow only WARNS between its pixel limit (~89 Mpx) and twice it; both must be errors.
    path = tmp_path / "bomb.png"
    png_header_only(path, side, side)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ImpError, match="too large"):
            load_image(path)


def test_error_messages_are_one_line(tmp_path: Path) -> None:
    path = tmp_path / "noise.jpg"
    path.write_bytes(b"\xff\xd8\xff" + bytes(range(256)) * 4)
    with pytest.raises(ImpError) as info:
        load_image(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)
