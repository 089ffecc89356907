"""Loading images: formats, EXIF orientation, bit depth, and resizing with a remembered scale."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class LoadedImage:
    """An image ready for feature extraction.

    gray: (h, w) float32 in [0, 1], the RESIZED image; scale: (sx, sy) such that
    original_xy = resized_xy * scale; original_size: (width, height) before resizing.
    """

    gray: np.ndarray
    scale: tuple[float, float]
    original_size: tuple[int, int]
    path: str | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the resized image."""
        return int(self.gray.shape[1]), int(self.gray.shape[0])

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """Map (N, 2) resized-pixel coordinates to original pixels."""
        # Pixel centres: x_orig + 0.5 = (x_res + 0.5) * s.
        s = np.asarray(self.scale, np.float32)
        return (xy + 0.5) * s - 0.5
