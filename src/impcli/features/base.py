"""What every feature extractor returns, and the interface it implements."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..io.images import LoadedImage, positive_int_or_none


@dataclass
class Features:
    """Keypoints of one image, in ORIGINAL image pixels.

    keypoints: (N, 2) float32 x, y; scores: (N,) float32 in [0, 1];
    descriptors: (N, D) float32; image_size: (width, height) of the original image.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def dim(self) -> int:
        return int(self.descriptors.shape[1])

    def subset(self, index: np.ndarray) -> "Features":
        return Features(self.keypoints[index], self.scores[index], self.descriptors[index], self.image_size)

    @staticmethod
    def empty(image_size: tuple[int, int], dim: int) -> "Features":
        return Features(
            np.zeros((0, 2), np.float32), np.zeros((0,), np.float32), np.zeros((0, dim), np.float32), image_size
        )


class Extractor(Protocol):
    """Turns a loaded image into Features (coordinates in original pixels).

    `from_options` is the constructor the registry in `impcli.features` calls; options a type
    has no use for are ignored.
    """

    name: str
    descriptor_dim: int

    @classmethod
    def from_options(cls, max_keypoints: int | None = 2048, device: str = "cpu",
                     weights: str | os.PathLike[str] | None = None, colour: bool = False,
                     detection_threshold: float | None = None) -> Extractor: ...

    def extract(self, image: LoadedImage) -> Features: ...


def wants_colour(extractor: object) -> bool:
    """Does this extractor read colour (`LoadedImage.rgb`)? An extractor says so with a true
    `colour` attribute; the others are given grey only, which saves the colour copy."""
    return bool(getattr(extractor, "colour", False))


def check_max_keypoints(max_keypoints: int | None) -> int | None:
    """Validate a keypoint budget: a positive integer, or None for no limit."""
    return positive_int_or_none(max_keypoints, "max_keypoints")


def rank_keypoints(xy: np.ndarray, scores: np.ndarray, limit: int | None = None) -> np.ndarray:
    """Indices of the `limit` best keypoints, best first.

    Ties in score are broken by y, then x, so that the order (and therefore which points
    survive the cut) does not depend on the detector's internal order.
    """
    order = np.lexsort((xy[:, 0], xy[:, 1], -scores))
    return order if limit is None else order[:limit]
