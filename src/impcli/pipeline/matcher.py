"""The Python API: `Matcher(...).match(a, b)`, used by the CLI and every evaluation."""

from __future__ import annotations

import contextlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterator, Union

import numpy as np
import torch

from ..errors import ImpError
from ..devices import precision_name, resolve_device, resolve_precision, set_threads
from ..features import get_extractor
from ..features.base import Features, wants_colour
from ..geometry.pose import implausible_camera
from ..io.images import load_image
from ..models.imp import IMP, load_model
from ..models.lightglue import LightGlue, load_lightglue
from ..weights import resolve_weights
from .geometry import final_geometry
from .iterative import run_loop
from .options import MatcherOptions
from .result import MatchResult
from .trace import TraceEntry

ImageInput = Union[str, os.PathLike, np.ndarray]
MATCHER_WEIGHTS_ENV = "IMPCLI_MATCHER_WEIGHTS"
LIGHTGLUE_WEIGHTS_ENV = "IMPCLI_LIGHTGLUE_WEIGHTS"
#: Feature types whose matcher weights ship in weights/ (model cards beside them).
SHIPPED_MATCHERS = ("rootsift", "aliked")


def find_matcher_weights(features: str, explicit: str | os.PathLike | None = None) -> Path:
    """imp_<features>.pt from an explicit path, $IMPCLI_MATCHER_WEIGHTS, weights/ or the user cache."""
    try:
        return resolve_weights(f"imp_{features}.pt", explicit=explicit, env_var=MATCHER_WEIGHTS_ENV)
    except ImpError as exc:
        hint = ""
        if features not in SHIPPED_MATCHERS:
            hint = (
                f" No {features} matcher weights are shipped; train them with "
                f"`imp train --features {features}` (SuperPoint needs your own superpoint_v1.pth)."
            )
        raise ImpError(f"{exc}{hint}") from None


def find_lightglue_weights(features: str, explicit: str | os.PathLike | None = None) -> Path:
    """lightglue_<features>.pt (ours, `tools/convert_lightglue.py`) or a published LightGlue .pth given
    explicitly, from an explicit path, $IMPCLI_LIGHTGLUE_WEIGHTS, weights/ or the user cache."""
    try:
        return resolve_weights(f"lightglue_{features}.pt", explicit=explicit, env_var=LIGHTGLUE_WEIGHTS_ENV)
    except ImpError as exc:
        hint = "" if features == "aliked" else (
            f" LightGlue weights ship for aliked only; convert LightGlue's published {features} weights with "
            f"tools/convert_lightglue.py --features {features} --source FILE.")
        raise ImpError(f"{exc}{hint}") from None


def load_network(options: MatcherOptions, device: torch.device) -> tuple[IMP | LightGlue, Path]:
    """The network `options.network` names, from the weights file `options` leads to."""
    if options.network_used == "lightglue":
        path = find_lightglue_weights(options.features, options.weights)
        return load_lightglue(path, device, features=options.features)[0], path
    path = find_matcher_weights(options.features, options.weights)
    return load_model(path, device), path


def _intrinsics(K: Any) -> np.ndarray | None:
    if K is None:
        return None
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ImpError("intrinsics must be a finite 3x3 matrix with positive focal lengths")
    return K


class Matcher:
    """Extracts features and matches two images with IMP or EIMP.

    Holds only what does not change between calls (options, extractor, network weights).
    """

    def __init__(self, options: MatcherOptions | None = None, *, model: IMP | LightGlue | None = None,
                 **changes: Any):
        """`Matcher(MatcherOptions(...))`, or keyword arguments naming MatcherOptions fields
        (`Matcher(mode="eimp", max_keypoints=1024)`, `Matcher(network="lightglue", features="aliked")`),
        or both (the keywords win).

        `model` (a loaded IMP, or LightGlue with network="lightglue") takes the place of the weights file.
        """
        if options is None:
            options = MatcherOptions()
        elif not isinstance(options, MatcherOptions):
            raise ImpError(f"Matcher takes a MatcherOptions or keyword arguments, not {type(options).__name__}")
        self.options = options.replace(**changes) if changes else options
        o = self.options
        # Given threads, or the default for this machine and its load (impcli.devices.default_threads).
        set_threads(o.threads)
        # Trained assignments are sharp: their tails underflow into denormal floats, which
        # x86 CPUs compute 10-100x slower. Flushing them to zero changes no match.
        torch.set_flush_denormal(True)
        self.device = resolve_device(o.device)
        #: What the network blocks run in (o.precision resolved for this machine).
        self.precision = resolve_precision(o.precision, self.device)
        if model is None:
            model, path = load_network(o, self.device)
            self.weights_path: Path | None = path
        else:
            if isinstance(model, LightGlue) != (o.network_used == "lightglue"):
                raise ImpError(f"the model given is a {type(model).__name__} network, not the {o.network_used} "
                               "network the options name")
            self.weights_path = None
            model = model.to(self.device).eval()
        self.model = model
        if model.config.features != o.features:
            raise ImpError(
                f"the matcher weights are for {model.config.features!r} features, not {o.features!r}"
            )
        self.extractor = get_extractor(o.features, max_keypoints=o.max_keypoints, device=str(self.device),
                                       weights=o.feature_weights, colour=o.colour,
                                       detection_threshold=o.detection_threshold)
        if self.extractor.descriptor_dim != model.config.descriptor_dim:
            raise ImpError("the matcher weights do not fit the descriptor size of the features")

    # ---------------------------------------------------------------------------------------
    def extract(self, image: ImageInput) -> Features:
        """Features of one image (coordinates in original pixels)."""
        loaded = load_image(image, resize=self.options.resize, max_pixels=self.options.max_pixels,
                            colour=wants_colour(self.extractor))
        return self.extractor.extract(loaded)

    def match(self, image0: ImageInput, image1: ImageInput, K0: Any = None, K1: Any = None) -> MatchResult:
        """Match two images (paths or numpy arrays); K0 / K1 are optional 3x3 intrinsics."""
        t0 = time.perf_counter()
        feats0, feats1 = self.extract_pair(image0, image1)
        t_extract = time.perf_counter() - t0
        result = self.match_features(feats0, feats1, K0, K1)
        result.timing["extract_s"] = t_extract
        result.timing["total_s"] = t_extract + result.timing["match_s"]
        path0, path1 = (str(p) if isinstance(p, (str, os.PathLike)) else None for p in (image0, image1))
        result.paths = (path0, path1)
        return result

    @contextlib.contextmanager
    def extraction_pool(self) -> Iterator[ThreadPoolExecutor]:
        """Threads to extract images in: two, with one OpenCV thread each, for an extractor that
        says it gains from that (`images_in_parallel`) when this process has two threads or more;
        otherwise one. OpenCV's thread count is given back after."""
        threads = torch.get_num_threads()
        parallel = getattr(self.extractor, "images_in_parallel", False) and threads >= 2
        if parallel:
            import cv2

            cv2.setNumThreads(1)
        pool = ThreadPoolExecutor(2 if parallel else 1)
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            if parallel:
                cv2.setNumThreads(threads)

    def extract_pair(self, image0: ImageInput, image1: ImageInput) -> tuple[Features, Features]:
        """Both images' features, side by side where the extractor gains from it (`extraction_pool`)."""
        with self.extraction_pool() as pool:
            first, second = pool.submit(self.extract, image0), pool.submit(self.extract, image1)
            return first.result(), second.result()

    def match_features(self, feats0: Features, feats1: Features, K0: Any = None, K1: Any = None) -> MatchResult:
        """Match precomputed features (as `imp batch` does with its feature cache)."""
        K0, K1 = _intrinsics(K0), _intrinsics(K1)
        if (K0 is None) != (K1 is None):
            raise ImpError("give intrinsics for both images or for neither")
        for name, K, feats in (("K0", K0, feats0), ("K1", K1, feats1)):
            problem = None if K is None else implausible_camera(K, feats.image_size)
            if problem:
                raise ImpError(f"implausible intrinsics {name}: {problem}")
        start = time.perf_counter()
        flags: list[str] = []
        matches = np.zeros((0, 2), np.int64)
        scores = np.zeros((0,), np.float32)
        iterations: list[TraceEntry] = []
        if len(feats0) < 2 or len(feats1) < 2:
            flags.append("few_keypoints")
        else:
            outcome = run_loop(self.model, feats0, feats1, self.options, K0, K1, precision=self.precision)
            matches, scores, iterations = outcome.matches, outcome.scores, outcome.iterations
            flags += outcome.flags

        # The final geometry comes from the final matches.
        x0 = feats0.keypoints[matches[:, 0]] if len(matches) else np.zeros((0, 2), np.float32)
        x1 = feats1.keypoints[matches[:, 1]] if len(matches) else np.zeros((0, 2), np.float32)
        final = final_geometry(x0, x1, feats0.image_size, feats1.image_size, K0, K1, self.options)
        g, reasons = final.geometry, final.reasons
        flags += final.flags
        inliers = g.inliers  # all False when no model fitted
        return MatchResult(
            keypoints0=feats0.keypoints,
            keypoints1=feats1.keypoints,
            matches=matches,
            scores=scores,
            inliers=np.asarray(inliers, bool),
            image_size0=feats0.image_size,
            image_size1=feats1.image_size,
            F=g.F,
            E=g.E if K0 is not None else None,
            R=g.R if K0 is not None else None,
            t=g.t if K0 is not None else None,
            iterations=iterations,
            flags=sorted(set(flags), key=flags.index),
            reasons=reasons,
            timing={"match_s": time.perf_counter() - start},
            config={**self.options.to_dict(), "precision_used": precision_name(self.precision),
                    "network_used": self.options.network_used,
                    "model": self.model.config.to_dict(),
                    "weights": str(self.weights_path) if self.weights_path else None},
        )
