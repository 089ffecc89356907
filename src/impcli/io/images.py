"""Loading images: formats, EXIF orientation, bit depth, and resizing with a remembered scale.

Everything ends as one grey float32 image in [0, 1] plus the scale that maps its pixels back
to the ORIGINAL image (the image as displayed, i.e. after EXIF orientation).
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Union

import cv2
import numpy as np
from PIL import Image, ImageFile, ImageOps

from ..errors import ImpError

#: Formats we open. Limiting Pillow to these keeps it from "recognising" arbitrary bytes
#: as one of its rarer formats. PGM/PBM belong to Pillow's PPM plugin.
SUPPORTED_FORMATS: tuple[str, ...] = ("JPEG", "PNG", "PPM", "TIFF", "WEBP", "BMP", "GIF", "JPEG2000")

#: An image needs at least this many pixels per side to have a gradient at all.
MIN_SIDE = 2

#: Files with more pixels are refused unless a higher limit is given (--max-pixels): Pillow's
#: own decompression-bomb limit, 89.5 MP (a 2 GB RGBA image's worth of pixels).
DEFAULT_MAX_PIXELS = 89_478_485

_ORIENTATION = 0x0112  # the EXIF orientation tag

#: Rows converted to grey at a time: a large colour image never exists as float32 RGB.
_ROWS_PER_CHUNK = 256

# ITU-R BT.601 luma, the weights Pillow and OpenCV use for grey conversion.
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)

ImageSource = Union[str, os.PathLike, np.ndarray]


@dataclass
class LoadedImage:
    """An image ready for feature extraction.

    gray: (h, w) float32 in [0, 1], the RESIZED image; scale: (sx, sy), the size of one resized
    pixel in original pixels; original_size: (width, height) before resizing (after EXIF
    orientation). Coordinates follow the pixel-centre convention, see `to_original`.
    rgb: (h, w, 3) float32 in [0, 1], the same resized image in colour, when it was loaded with
    ``colour=True`` from a colour source (None otherwise: grey sources stay grey).
    """

    gray: np.ndarray
    scale: tuple[float, float]
    original_size: tuple[int, int]
    path: str | None = None
    rgb: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the resized image."""
        return int(self.gray.shape[1]), int(self.gray.shape[0])

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """Map (N, 2) resized-pixel coordinates to original pixels."""
        # Pixel centres: x_orig + 0.5 = (x_res + 0.5) * s.
        s = np.asarray(self.scale, np.float32)
        return (xy + 0.5) * s - 0.5


def load_image(source: ImageSource, resize: int | None = 1024,
               max_pixels: int | None = DEFAULT_MAX_PIXELS, colour: bool = False) -> LoadedImage:
    """Load an image file or array as grey float32, its long side at most `resize` pixels.

    `source` is a path (JPEG, PNG, PGM/PPM, TIFF, WebP, BMP, GIF) or a numpy array (uint8,
    uint16 or float; HxW, HxWx3 or HxWx4, colour in RGB order). `resize` None or 0 keeps the
    original size; images are never upscaled. A file of more than `max_pixels` pixels is
    refused before it is decoded (None: no limit); a JPEG at least twice the working size is
    decoded straight to a reduced size, so memory follows the working size, not the file's.
    `colour` also keeps the resized colour image (`LoadedImage.rgb`) for extractors that
    read colour (ALIKED). Raises ImpError on any unreadable input.
    """
    target = _check_resize(resize)
    if isinstance(source, np.ndarray):
        array, path, original = source, None, None
    elif isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        array, original = _decode_file(Path(path), target, positive_int_or_none(max_pixels, "max_pixels"))
    else:
        raise ImpError(f"cannot load an image from a {type(source).__name__}; give a path or a numpy array")
    name = path if path is not None else "array"
    loaded = _resized(_gray_from_array(array, name), target, path, original)
    if colour:
        loaded.rgb = _colour_at(array, loaded.size, name)
    return loaded


def _colour_at(array: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray | None:
    """The colour channels of a decoded image at the working size `size`, float32 in [0, 1];
    None for a grey image. Resized in the source type, so a large photo never exists as
    float32 RGB at full size."""
    if array.ndim != 3 or array.shape[2] < 3:
        return None
    rgb = _native_order(array[:, :, :3])
    if rgb.dtype not in (np.uint8, np.uint16):
        rgb = _to_unit_range(rgb, name).astype(np.float32)
    if (rgb.shape[1], rgb.shape[0]) != size:
        rgb = cv2.resize(np.ascontiguousarray(rgb), size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(_to_unit_range(rgb, name), dtype=np.float32)


def _check_resize(resize: int | None) -> int | None:
    """Validate `resize`; None means no limit on the long side."""
    if resize is None or resize == 0:
        return None
    if isinstance(resize, bool) or not isinstance(resize, (int, np.integer)) or resize < 0:
        raise ImpError(f"resize must be a positive integer, 0 or None, not {resize!r}")
    return int(resize)


def positive_int_or_none(value: int | None, name: str) -> int | None:
    """`value` as an int when it is a positive integer, None for None; ImpError otherwise."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ImpError(f"{name} must be a positive integer or None, not {value!r}")
    return int(value)



def _resized(gray: np.ndarray, target: int | None, path: str | None,
             original: tuple[int, int] | None = None) -> LoadedImage:
    """Shrink `gray` so its long side is at most `target`, remembering the per-axis scale.

    `original`: the (width, height) of the image in the file when `gray` was decoded at a
    reduced size already; the working size and the scales are computed from it, so they are
    the same as for a full decode.
    """
    h, w = gray.shape
    name = path if path is not None else "array"
    if original is not None:
        w, h = original
    if w < MIN_SIDE or h < MIN_SIDE:
        raise ImpError(f"image too small: {name} is {w}x{h} pixels, need at least {MIN_SIDE}x{MIN_SIDE}")
    if target is None or max(w, h) <= target:
        return LoadedImage(gray, (1.0, 1.0), (w, h), path)
    factor = target / max(w, h)
    new_w = min(w, max(MIN_SIDE, round(w * factor)))
    new_h = min(h, max(MIN_SIDE, round(h * factor)))
    # INTER_AREA averages the source pixels under each target pixel: no aliasing when shrinking.
    small = cv2.resize(gray, (new_w, new_h), interpolation=cv2.INTER_AREA)
    # Per-axis scales, exact for the rounded size, so that borders map onto borders.
    return LoadedImage(small, (w / new_w, h / new_h), (w, h), path)


# --- files -----------------------------------------------------------------------------------


def _decode_file(path: Path, target: int | None, max_pixels: int | None) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode an image file to an array (grey, RGB or RGBA, its own type), EXIF orientation applied.

    Returns the pixels (reduced already for a large JPEG, see `_draft`) and the
    (width, height) of the full image as displayed.
    """
    if not path.exists():
        raise ImpError(f"image not found: {path}")
    if path.is_dir():
        raise ImpError(f"not an image file but a directory: {path}")
    if path.stat().st_size == 0:
        raise ImpError(f"image file is empty (0 bytes): {path}")
    with _strict_pillow():
        try:
            with _open_unlimited(path) as image:
                width, height = image.size
                if max_pixels is not None and width * height > max_pixels:
                    raise ImpError(
                        f"image too large to load safely: {path} is {width}x{height} = {width * height / 1e6:.1f} MP, "
                        f"over the limit of {max_pixels / 1e6:.1f} MP (raise it with --max-pixels)"
                    )
                _draft(image, target)
                image.load()
                if _transposed(image):
                    width, height = height, width
                image = _oriented(image)
                array = np.asarray(_decodable(image))
        except ImpError:
            raise
        except Image.UnidentifiedImageError:
            formats = ", ".join(SUPPORTED_FORMATS)
            raise ImpError(f"unknown or corrupt image format: {path} (supported: {formats})") from None
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
            raise ImpError(f"image too large to load safely: {path} ({_first_line(exc)})") from None
        except Exception as exc:  # noqa: BLE001 - Pillow's decoders raise many types for bad data
            raise ImpError(f"cannot read image {path}: {_first_line(exc)}") from None
    return array, (width, height)


#: Pillow's pixel limit is one global; it is lifted only while a file's header is read.
_PILLOW_LIMIT = threading.Lock()


def _open_unlimited(path: Path) -> Image.Image:
    """Image.open without Pillow's own pixel limit: `max_pixels` replaces it (checked by the
    caller from the header, before any pixel is decoded)."""
    with _PILLOW_LIMIT:
        previous = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            return Image.open(path, formats=SUPPORTED_FORMATS)
        finally:
            Image.MAX_IMAGE_PIXELS = previous


def _draft(image: Image.Image, target: int | None) -> None:
    """Let a JPEG decode at 1/2, 1/4 or 1/8 of its size when that still covers the working size.

    libjpeg scales in the DCT domain, so an 81 MP photo read for a 640 px working size never
    exists at full size in memory. Images less than twice the working size are decoded in
    full as before (their pixels, hence their keypoints, stay exactly the same).
    """
    if target is None or image.format != "JPEG":
        return
    width, height = image.size
    factor = target / max(width, height)
    if factor > 0.5:
        return
    needed = (max(MIN_SIDE, math.ceil(width * factor)), max(MIN_SIDE, math.ceil(height * factor)))
    image.draft(image.mode, needed)


def _transposed(image: Image.Image) -> bool:
    """Does the EXIF orientation swap width and height (orientations 5 to 8)?"""
    try:
        return image.getexif().get(_ORIENTATION, 1) in (5, 6, 7, 8)
    except Exception:  # noqa: BLE001 - broken EXIF is ignored, as in _oriented
        return False


@contextmanager
def _strict_pillow() -> Iterator[None]:
    """Make Pillow fail on truncated files and on decompression bombs instead of warning.

    Pillow decodes truncated files partially (grey padding) when LOAD_TRUNCATED_IMAGES is set,
    and only warns for huge images below twice its pixel limit; both must be errors here.
    The global flag is restored afterwards, whoever set it.
    """
    previous = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with quiet_pillow():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            yield
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = previous


@contextmanager
def quiet_pillow() -> Iterator[None]:
    """Silence the UserWarnings Pillow prints about damaged files ("Corrupt EXIF data", "Truncated
    File Read"): the file is then read or refused with one ImpError line, and two lines of
    warning on stderr before that line would only bury it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"PIL(\.|$)")
        yield


def _oriented(image: Image.Image) -> Image.Image:
    """Apply the EXIF orientation tag, so that the image is what a viewer shows."""
    try:
        return ImageOps.exif_transpose(image)
    except Exception:  # noqa: BLE001 - broken EXIF is metadata damage; the pixels are still good
        return image


def _decodable(image: Image.Image) -> Image.Image:
    """Bring rare Pillow modes to one that numpy reads directly: L, I;16*, I, F, RGB or RGBA."""
    if image.mode in ("L", "I", "F", "RGB", "RGBA") or image.mode.startswith("I;16"):
        return image
    if image.mode in ("P", "PA", "LA", "La", "RGBa"):
        # Palette images may carry transparency; RGBA keeps Pillow from warning about it.
        return image.convert("RGBA")
    # 1-bit, CMYK, YCbCr, LAB, HSV ...: Pillow knows how to get RGB from each.
    return image.convert("RGB")


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type when it has none."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# --- arrays ----------------------------------------------------------------------------------


def _gray_from_array(array: np.ndarray, name: str) -> np.ndarray:
    """Turn an HxW, HxWx1, HxWx3 (RGB) or HxWx4 (RGBA) array into grey float32 in [0, 1]."""
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 3 and array.shape[2] == 4:
        # Alpha says how much of a pixel is covered, not how bright it is; like OpenCV and
        # Pillow we keep the colour and drop alpha.
        array = array[:, :, :3]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise ImpError(f"unsupported image shape {array.shape} for {name}: need HxW, HxWx3 or HxWx4")
    if array.size == 0:
        raise ImpError(f"image too small: {name} has shape {array.shape}")
    array = _native_order(array)
    if array.ndim == 3 and array.dtype in (np.uint8, np.uint16):
        # A fixed scale per type: rows can be converted a block at a time, with the same result.
        gray = np.empty(array.shape[:2], np.float32)
        for start in range(0, array.shape[0], _ROWS_PER_CHUNK):
            rows = slice(start, start + _ROWS_PER_CHUNK)
            gray[rows] = _to_unit_range(array[rows], name) @ _LUMA
        # The weights sum to 1 + 1e-7 in float32: white would read 1.0000001.
        return np.minimum(gray, 1.0, out=gray)
    unit = _to_unit_range(array, name)
    if unit.ndim == 3:
        unit = np.minimum(unit @ _LUMA, 1.0)
    return np.ascontiguousarray(unit, dtype=np.float32)


def _native_order(array: np.ndarray) -> np.ndarray:
    """`array` in this machine's byte order: big-endian 16-bit data (PGM, some TIFFs) would not
    compare equal to np.uint16."""
    return array if array.dtype.isnative else array.astype(array.dtype.newbyteorder("="))


def _to_unit_range(array: np.ndarray, name: str) -> np.ndarray:
    """Scale intensities to [0, 1] according to the array's type.

    uint8 and uint16 are divided by their full range (so 16-bit data keeps its precision).
    Other integers (Pillow's 32-bit "I" mode) are treated as 16-bit when they fit.
    Floats inside [0, 1] are kept; other floats are stretched linearly to [0, 1].
    """
    if array.dtype == np.bool_:
        return array.astype(np.float32)
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    if array.dtype == np.uint16:
        return array.astype(np.float32) / 65535.0
    if np.issubdtype(array.dtype, np.integer):
        lo, hi = int(array.min()), int(array.max())
        if lo >= 0 and hi <= 65535:
            return array.astype(np.float32) / 65535.0
        return _stretched(array.astype(np.float64))
    if np.issubdtype(array.dtype, np.floating):
        if not np.all(np.isfinite(array)):
            raise ImpError(f"image {name} contains NaN or infinite values")
        if array.min() >= 0.0 and array.max() <= 1.0:
            return array.astype(np.float32)
        return _stretched(array.astype(np.float64))
    raise ImpError(f"unsupported pixel type {array.dtype} for {name}")


def _stretched(array: np.ndarray) -> np.ndarray:
    """Map the value range of `array` linearly onto [0, 1]; a constant image becomes 0."""
    lo, hi = float(array.min()), float(array.max())
    if hi <= lo:
        return np.zeros(array.shape, np.float32)
    return ((array - lo) / (hi - lo)).astype(np.float32)
