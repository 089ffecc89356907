"""Feature extractors, looked up by name.

A new feature type is one module here with a class implementing `base.Extractor` (including
its `from_options` classmethod) plus one line in `_REGISTRY`. Modules are imported only when
asked for, so that choosing RootSIFT never imports torch.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING

from ..errors import ImpError

if TYPE_CHECKING:
    from .base import Extractor, Features

# name -> (module in this package, class name)
_REGISTRY: dict[str, tuple[str, str]] = {
    "rootsift": ("rootsift", "RootSIFT"),
    "superpoint": ("superpoint", "SuperPoint"),
    "aliked": ("aliked", "ALIKED"),
}

#: The names `get_extractor` accepts.
EXTRACTORS: tuple[str, ...] = tuple(_REGISTRY)


def get_extractor(
    name: str,
    max_keypoints: int | None = 2048,
    device: str = "cpu",
    weights: str | os.PathLike[str] | None = None,
    colour: bool = False,
    detection_threshold: float | None = None,
) -> Extractor:
    """Build the extractor called `name` (case-insensitive); ImpError for an unknown name.

    `weights` is the weight file of learned extractors; types without weights ignore it,
    as CPU-only types ignore `device`, grey-only types (RootSIFT, SuperPoint) `colour`, and
    RootSIFT `detection_threshold` (None: the extractor's own default).
    """
    return extractor_class(name).from_options(max_keypoints=max_keypoints, device=device, weights=weights,
                                              colour=colour, detection_threshold=detection_threshold)


def takes_detection_threshold(name: str) -> bool:
    """Does the feature type `name` have a keypoint score threshold (ALIKED, SuperPoint: class
    attribute `takes_detection_threshold`), or rank without one (RootSIFT, by response)?"""
    return bool(getattr(extractor_class(name), "takes_detection_threshold", False))


def reads_colour(name: str) -> bool:
    """Can the feature type `name` read colour images (ALIKED, class attribute `reads_colour`),
    or grey only (RootSIFT, SuperPoint)?"""
    return bool(getattr(extractor_class(name), "reads_colour", False))


def extractor_class(name: str) -> type[Extractor]:
    """The class registered as `name` (imports its module); ImpError for an unknown name."""
    key = str(name).strip().lower()
    if key not in _REGISTRY:
        raise ImpError(f"unknown feature type {name!r}; known: {', '.join(EXTRACTORS)}")
    module_name, class_name = _REGISTRY[key]
    return getattr(importlib.import_module(f".{module_name}", __name__), class_name)


def __getattr__(name: str):
    # Lazy, so that reading EXTRACTORS (the CLI's choices) does not import OpenCV and numpy.
    if name in ("Extractor", "Features"):
        from . import base

        return getattr(base, name)
    raise AttributeError(name)


__all__ = ["EXTRACTORS", "Extractor", "Features", "extractor_class", "get_extractor"]
