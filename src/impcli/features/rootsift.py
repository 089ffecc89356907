"""RootSIFT: OpenCV's SIFT keypoints with Hellinger-normalised descriptors (Arandjelovic 2012).

Comparing sqrt(L1-normalised SIFT) vectors with the Euclidean distance equals comparing the
original histograms with the Hellinger kernel, which matches better than plain SIFT.
"""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

from ..io.images import LoadedImage
from .base import Features, check_max_keypoints, rank_keypoints


#: Candidates described in one pass, per keypoint asked for: room above the cut for the
#: orientation copies SIFT makes of a point (14.5 % of the candidates on the dev images at
#: 1024 px, at most 18.8 %).
DESCRIBE_MARGIN = 1.5


class RootSIFT:
    """SIFT detector + RootSIFT descriptor, top `max_keypoints` by detector response."""

    name = "rootsift"
    descriptor_dim = 128
    #: Two images may be extracted side by side, one OpenCV thread each (`Matcher.match`): SIFT
    #: releases the GIL and parallelises poorly inside one image (the example pair at 1024 px:
    #: 0.28 s side by side against 0.49 s one after the other with two threads each).
    images_in_parallel = True

    def __init__(
        self,
        max_keypoints: int | None = 2048,
        contrast_threshold: float = 0.02,
        edge_threshold: float = 10.0,
        n_octave_layers: int = 3,
        sigma: float = 1.6,
    ) -> None:
        """`contrast_threshold` is half OpenCV's default (0.04): the top-N cut already keeps the
        strongest points on textured images, and on low-texture (indoor) images the default
        leaves only a few hundred candidates at 640x480."""
        self.max_keypoints = check_max_keypoints(max_keypoints)
        self.contrast_threshold = float(contrast_threshold)
        self.edge_threshold = float(edge_threshold)
        self.n_octave_layers = int(n_octave_layers)
        self.sigma = float(sigma)

    @classmethod
    def from_options(cls, max_keypoints: int | None = 2048, device: str = "cpu", weights: object = None,
                     colour: bool = False, detection_threshold: float | None = None) -> "RootSIFT":
        """Registry constructor; SIFT runs on the CPU on grey images, has no weights and ranks by
        response, so the other options are ignored."""
        return cls(max_keypoints=max_keypoints)

    def _sift(self, nfeatures: int = 0) -> cv2.SIFT:
        # Precise upscaling: the default 2x upsampling of the first octave shifts every
        # keypoint by +0.25 pixel (more after our resize), a bias that reaches the pose.
        return cv2.SIFT.create(
            nfeatures=nfeatures,
            nOctaveLayers=self.n_octave_layers,
            contrastThreshold=self.contrast_threshold,
            edgeThreshold=self.edge_threshold,
            sigma=self.sigma,
            enable_precise_upscale=True,
        )

    def extract(self, image: LoadedImage) -> Features:
        """Detect, keep the strongest distinct keypoints, describe them; coordinates in original pixels."""
        gray8 = np.clip(np.rint(image.gray * 255.0), 0, 255).astype(np.uint8)  # SIFT takes 8-bit only
        found = self._one_pyramid(gray8) if self.max_keypoints is not None else None
        if found is None:
            found = self._two_pyramids(gray8)
        return self._features(image, *found)

    def _one_pyramid(self, gray8: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The strongest distinct keypoints and their SIFT descriptors from one scale space, or None.

        OpenCV's own cut (`nfeatures`) keeps the strongest candidates, orientation copies and
        ties included, and describes only those. It returns them reordered; put back in the
        order `detect` gives (which decides the copy of a point `_strongest_per_location`
        keeps), they give `_two_pyramids`' result exactly, wherever the cut holds
        `max_keypoints` distinct points; None where it may not. One scale space instead of two:
        1.1-1.5x faster on every dev set, the same keypoints and descriptors on all of them.
        """
        assert self.max_keypoints is not None
        limit = math.ceil(DESCRIBE_MARGIN * self.max_keypoints)
        # A fresh detector per call: cheap, and safe when extractors are shared across threads.
        detected, sift_descriptors = self._sift(limit).detectAndCompute(gray8, None)
        if not detected or sift_descriptors is None:
            return _nothing(self.descriptor_dim)
        xy, response = _geometry(detected)
        order = _detection_order(detected, xy, response)
        xy, response, sift_descriptors = xy[order], response[order], sift_descriptors[order]
        chosen = _strongest_per_location(xy, response)
        if len(chosen) < self.max_keypoints and len(detected) >= limit:
            return None  # copies filled the cut: points it left out may belong in the top
        chosen = chosen[rank_keypoints(xy[chosen], response[chosen], self.max_keypoints)]
        return xy[chosen], response[chosen], sift_descriptors[chosen]

    def _two_pyramids(self, gray8: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detect every candidate, then describe only the strongest distinct ones."""
        # nfeatures=0: every candidate, ranked here.
        sift = self._sift()
        detected = sift.detect(gray8, None)
        if not detected:
            return _nothing(self.descriptor_dim)
        xy, response = _geometry(detected)
        chosen = _strongest_per_location(xy, response)
        chosen = chosen[rank_keypoints(xy[chosen], response[chosen], self.max_keypoints)]
        described, sift_descriptors = sift.compute(gray8, [detected[i] for i in chosen])
        if sift_descriptors is None or len(described) == 0:
            return _nothing(self.descriptor_dim)
        xy, response = _geometry(described)
        return xy, response, sift_descriptors

    def _features(self, image: LoadedImage, xy: np.ndarray, response: np.ndarray,
                  sift_descriptors: np.ndarray) -> Features:
        """RootSIFT descriptors, strongest first, scores relative to the strongest; original pixels."""
        descriptors, valid = root_sift(sift_descriptors)
        xy, response, descriptors = xy[valid], response[valid], descriptors[valid]
        if len(xy) == 0:
            return Features.empty(image.original_size, self.descriptor_dim)
        order = rank_keypoints(xy, response)
        scores = response[order] / max(float(response.max()), np.finfo(np.float32).tiny)
        return Features(
            image.to_original(xy[order]).astype(np.float32),
            scores.astype(np.float32),
            descriptors[order],
            image.original_size,
        )


def root_sift(descriptors: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """RootSIFT vectors (unit L2 norm) and a mask of the rows that were not all zero."""
    d = np.maximum(descriptors.astype(np.float32), 0.0)
    l1 = d.sum(axis=1, keepdims=True)
    valid = l1[:, 0] > eps
    root = np.sqrt(d / np.maximum(l1, eps))
    # sqrt of an L1-unit vector already has unit L2 norm; renormalise only for rounding.
    root /= np.maximum(np.linalg.norm(root, axis=1, keepdims=True), eps)
    return root.astype(np.float32), valid


def _geometry(keypoints: "Sequence[cv2.KeyPoint]") -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions and (N,) responses of OpenCV keypoints."""
    xy = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
    response = np.array([k.response for k in keypoints], np.float32)
    return xy, response


def _strongest_per_location(xy: np.ndarray, response: np.ndarray) -> np.ndarray:
    """Indices keeping one keypoint per position, the strongest.

    SIFT emits a copy of a keypoint for every dominant orientation; copies would crowd out
    other points in the top-N and give the matcher identical positions to choose between.
    """
    by_strength = rank_keypoints(xy, response)
    # np.unique reports the first occurrence of each position, i.e. the strongest one.
    _, first = np.unique(xy[by_strength], axis=0, return_index=True)
    return by_strength[np.sort(first)]


def _nothing(dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """No keypoints, in the (xy, response, descriptors) form of the detection passes."""
    return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, dim), np.float32)


def _detection_order(keypoints: "Sequence[cv2.KeyPoint]", xy: np.ndarray,
                     response: np.ndarray) -> np.ndarray:
    """The order OpenCV's SIFT `detect` returns keypoints in (it sorts them to remove exact
    duplicates): x, y ascending, then size descending, angle ascending, response and octave
    descending. `xy` and `response` are the keypoints' own (`_geometry`)."""
    size = np.array([k.size for k in keypoints])
    angle = np.array([k.angle for k in keypoints])
    octave = np.array([k.octave for k in keypoints])
    return np.lexsort((-octave, -response, angle, -size, xy[:, 1], xy[:, 0]))
