"""Surface textures: random crops of photographs, repeated patterns and procedural surfaces."""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from .types import Texture


def repeated_probability(p: float) -> float:
    """``p`` as a float; ValueError unless it is a probability (``TextureBank.repeated``)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"repeated must be a probability in [0, 1], got {p}")
    return float(p)


class TextureBank:
    """Random texture crops from a folder of photographs, plus procedural surfaces.

    Without a folder (``folder=None``) the bank is procedural only: where it would crop a
    photograph it crops a procedural "photograph" instead (:func:`procedural_photo`), so
    pairs can be made anywhere, at the cost of less natural surfaces than real photos.
    Decoded photographs are kept in a small LRU cache; the bank is deterministic given the
    random generator passed to each call (the file list is sorted).
    """

    def __init__(self, folder: str | Path | None = None, cache_size: int = 256, repeated: float = 0.0):
        self.repeated = repeated_probability(repeated)
        self.folder = Path(folder) if folder is not None else None
        self.files: list[Path] = []
        if self.folder is not None:
            exts = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
            if self.folder.is_dir():
                self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in exts)
            if not self.files:
                raise FileNotFoundError(f"no texture images found in {self.folder}")
        self._cache: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    @property
    def procedural(self) -> bool:
        """True when the bank has no photographs and draws procedural ones."""
        return self.folder is None

    def _photo(self, path: Path) -> np.ndarray:
        img = self._cache.get(path)
        if img is None:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise OSError(f"cannot read texture {path}")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            self._cache[path] = img
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(path)
        return img

    def photo_crop(self, rng: np.random.Generator) -> np.ndarray:
        """A random crop (random scale and aspect) of a random photograph, float32 in [0, 1]."""
        if self.procedural:
            img = procedural_photo(rng)
        else:
            img = self._photo(self.files[int(rng.integers(len(self.files)))])
        h, w = img.shape[:2]
        frac = rng.uniform(0.3, 1.0)
        aspect = math.exp(rng.uniform(-0.4, 0.4))
        cw = int(np.clip(frac * min(h, w) * aspect, 32, w))
        ch = int(np.clip(frac * min(h, w) / aspect, 32, h))
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw].astype(np.float32) / 255.0
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop)

    def repeated_crop(self, rng: np.random.Generator) -> np.ndarray:
        """A grid of near-copies of one small photo crop on a plain ground, float32 in [0, 1].

        Windows on a facade, prints on tiles, one product along a shelf: every copy gives
        nearly the same descriptor, so only the geometry of the scene can tell them apart.
        The grid is periodic (gaps on both sides of a cell), so it tiles with BORDER_WRAP.
        """
        ew = int(rng.integers(24, 97))
        eh = int(np.clip(ew * math.exp(rng.uniform(-0.5, 0.5)), 20, 128))
        element = cv2.resize(self.photo_crop(rng), (ew, eh), interpolation=cv2.INTER_AREA)
        cw = ew + max(2, int(ew * rng.uniform(0.15, 0.9)))
        ch = eh + max(2, int(eh * rng.uniform(0.15, 0.9)))
        nx, ny = int(rng.integers(3, 9)), int(rng.integers(2, 7))
        h, w = ch * ny, cw * nx
        img = np.broadcast_to(_random_colour(rng), (h, w, 3)).astype(np.float32)
        x0, y0 = (cw - ew) // 2, (ch - eh) // 2
        for j in range(ny):
            for i in range(nx):
                gain = 1.0 + rng.uniform(-0.05, 0.05)  # copies are alike, not pixel-identical
                dx, dy = rng.integers(-1, 2, 2)
                y, x = j * ch + y0 + int(dy), i * cw + x0 + int(dx)
                img[y : y + eh, x : x + ew] = element * gain
        img *= 1.0 + rng.uniform(0.01, 0.05) * _periodic_noise(rng, h, w, 1.5)[..., None]
        img += rng.uniform(0.003, 0.012) * _periodic_noise(rng, h, w, 0.3)[..., None]
        return np.clip(img, 0.0, 1.0)

    def sample(self, rng: np.random.Generator, p_procedural: float) -> Texture:
        """A photograph crop, or with probability ``p_procedural`` an indoor-like surface.

        With probability ``self.repeated`` (0 unless asked, which leaves the draws of older
        caches unchanged) the surface is a repeated pattern instead (:meth:`repeated_crop`).
        """
        if self.repeated > 0.0 and rng.random() < self.repeated:
            return Texture(self.repeated_crop(rng), cv2.BORDER_WRAP)
        if rng.random() >= p_procedural:
            return Texture(self.photo_crop(rng), cv2.BORDER_REFLECT_101)
        kind = rng.choice(["flat", "tiles", "bricks", "stripes", "checker", "blurred", "lowcontrast"],
                          p=[0.24, 0.14, 0.12, 0.12, 0.06, 0.18, 0.14])
        if kind == "blurred":
            crop = self.photo_crop(rng)
            sigma = rng.uniform(2.0, 8.0) * max(crop.shape[:2]) / 400.0
            return Texture(cv2.GaussianBlur(crop, (0, 0), sigma), cv2.BORDER_REFLECT_101)
        if kind == "lowcontrast":
            crop = self.photo_crop(rng)
            mean = crop.mean(axis=(0, 1), keepdims=True)
            return Texture((mean + rng.uniform(0.1, 0.35) * (crop - mean)).astype(np.float32), cv2.BORDER_REFLECT_101)
        return Texture(procedural_texture(rng, str(kind)), cv2.BORDER_WRAP)


def _periodic_noise(rng: np.random.Generator, h: int, w: int, beta: float) -> np.ndarray:
    """Zero-mean, unit-std noise with a 1/f^beta spectrum; periodic, so it tiles seamlessly."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spectrum = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f**beta
    spectrum[0, 0] = 0.0
    noise = np.fft.irfft2(spectrum, s=(h, w))
    return (noise / (noise.std() + 1e-12)).astype(np.float32)


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """A plausible surface colour: mostly desaturated, sometimes vivid."""
    grey = rng.uniform(0.15, 0.9)
    sat = rng.uniform(0.0, 0.5) if rng.random() < 0.8 else rng.uniform(0.5, 1.0)
    hue = rng.uniform(0.0, 1.0, 3)
    return np.clip(grey * (1.0 - sat + sat * 2.0 * hue / hue.sum() * 1.5), 0.02, 1.0).astype(np.float32)


def procedural_texture(rng: np.random.Generator, kind: str) -> np.ndarray:
    """A periodic indoor-like surface: flat, tiles, bricks, stripes or checker (float32 RGB)."""
    base = _random_colour(rng)
    if kind == "flat":
        h = w = 256
        img = np.broadcast_to(base, (h, w, 3)).copy()
    elif kind in ("tiles", "checker"):
        period = int(rng.integers(16, 64))
        n = int(rng.integers(3, 7))
        h = w = period * n
        y, x = np.mgrid[0:h, 0:w]
        cells = (y // period) * n + (x // period)
        if kind == "checker":
            other = _random_colour(rng)
            img = np.where((((y // period) + (x // period)) % 2 == 0)[..., None], base, other)
        else:
            jitter = 1.0 + rng.uniform(-0.06, 0.06, (n * n, 1)).astype(np.float32)
            img = base[None, :] * jitter[cells.ravel()].reshape(h, w, 1)
            grout = max(1, int(period * rng.uniform(0.04, 0.12)))
            line = ((y % period) < grout) | ((x % period) < grout)
            img = np.where(line[..., None], _random_colour(rng) * 0.8, img)
    elif kind == "bricks":
        bh = int(rng.integers(10, 32))
        bw = int(bh * rng.uniform(1.8, 3.2))
        rows, cols = int(rng.integers(4, 9)) * 2, int(rng.integers(2, 6))
        h, w = bh * rows, bw * cols
        y, x = np.mgrid[0:h, 0:w]
        row = y // bh
        xs = (x + (row % 2) * (bw // 2)) % w
        brick = row * cols + xs // bw
        jitter = 1.0 + rng.uniform(-0.12, 0.12, (rows * cols, 1)).astype(np.float32)
        img = base[None, :] * jitter[brick.ravel()].reshape(h, w, 1)
        mortar = max(1, int(bh * rng.uniform(0.08, 0.18)))
        line = ((y % bh) < mortar) | ((xs % bw) < mortar)
        img = np.where(line[..., None], np.clip(_random_colour(rng) * 0.3 + 0.5, 0, 1), img)
    elif kind == "stripes":
        period = int(rng.integers(6, 48))
        h, w = 64, period * int(rng.integers(4, 10))
        x = np.arange(w, dtype=np.float32)
        other = _random_colour(rng)
        if rng.random() < 0.5:
            wave = 0.5 + 0.5 * np.sin(2.0 * np.pi * x / period)
        else:
            wave = ((x % period) < period * rng.uniform(0.2, 0.8)).astype(np.float32)
        img = base[None, None, :] * wave[None, :, None] + other[None, None, :] * (1.0 - wave[None, :, None])
        img = np.broadcast_to(img, (h, w, 3)).copy()
    else:
        raise ValueError(f"unknown procedural texture kind {kind!r}")
    img = img.astype(np.float32)
    h, w = img.shape[:2]
    # Faint low-frequency stains and fine grain: real "textureless" walls are never exactly flat.
    img *= 1.0 + rng.uniform(0.01, 0.06) * _periodic_noise(rng, h, w, 1.5)[..., None]
    img += rng.uniform(0.003, 0.015) * _periodic_noise(rng, h, w, 0.3)[..., None]
    return np.clip(img, 0.0, 1.0)


def procedural_photo(rng: np.random.Generator) -> np.ndarray:
    """A stand-in photograph (uint8 RGB): coloured 1/f noise under a clutter of shapes.

    What the matcher needs from a photograph is texture at every scale with distinct
    corners and blobs; a 1/f background (natural images have about that spectrum) and
    random discs, rectangles and strokes give both, with no image files at all.
    """
    h, w = int(rng.integers(240, 481)), int(rng.integers(320, 641))
    img = _random_colour(rng)[None, None, :] * np.ones((h, w, 3), np.float32)
    for c in range(3):
        img[..., c] += rng.uniform(0.08, 0.2) * _periodic_noise(rng, h, w, rng.uniform(1.0, 2.0))
    img = np.clip(img * 255.0, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(40, 120))):
        colour = [int(v) for v in (_random_colour(rng) * 255.0)]
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.integers(3, max(4, min(h, w) // 6)))
        shape = rng.random()
        if shape < 0.4:
            cv2.circle(img, (x, y), size, colour, -1, cv2.LINE_AA)
        elif shape < 0.8:
            cv2.rectangle(img, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2.0))), colour, -1)
        else:
            end = (x + int(rng.integers(-3, 4) * size), y + int(rng.integers(-3, 4) * size))
            cv2.line(img, (x, y), end, colour, int(rng.integers(1, 5)), cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.7)
