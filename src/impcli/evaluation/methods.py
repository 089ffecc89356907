"""The methods an evaluation compares: IMP / EIMP through the Matcher, and baselines: nearest
neighbours, and LightGlue's own procedure on our LightGlue network ("lightglue").

A method is named by a spec ("imp", "nnrt:ratio=0.9", "imp:early_stop=false") or a (name,
options) tuple; every method of one run sees the same keypoints and, for the baselines, the
same robust estimator and threshold as the Matcher.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..errors import ImpError
from ..devices import resolve_device
from ..features import get_extractor
from ..features.base import Features, wants_colour
from ..io.images import load_image
from ..models.imp import IMP
from ..models.lightglue import LightGlue, load_lightglue
from ..models.nearest_neighbor import mutual_nn, nn_ratio
from ..pipeline.geometry import final_geometry
from ..pipeline.matcher import Matcher, find_lightglue_weights
from ..pipeline.options import MatcherOptions

PathLike = Union[str, os.PathLike]

LEARNED = ("imp", "eimp")
BASELINES = ("mnn", "nnrt", "lightglue")
DEFAULT_METHODS = ("imp", "eimp", "mnn", "nnrt")

# Options that must be the same for every method, or the keypoints would differ.
_SHARED_OPTIONS = {"features", "mode", "max_keypoints", "resize", "device"}
_LEARNED_OPTIONS = {f.name for f in fields(MatcherOptions)} - _SHARED_OPTIONS
_BASELINE_OPTIONS = {"mnn": set(), "nnrt": {"ratio", "mutual"},
                     "lightglue": {"depth_confidence", "width_confidence", "match_threshold"}}


@dataclass(frozen=True)
class MethodSpec:
    """A method to evaluate: a display name, a base method and its options."""

    name: str
    base: str  # one of LEARNED or BASELINES
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def learned(self) -> bool:
        return self.base in LEARNED


def parse_value(text: str) -> Any:
    """'true' / 'false' / 'none', an int, a float, or the text itself."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def _check_options(name: str, base: str, options: dict[str, Any]) -> None:
    allowed = _LEARNED_OPTIONS if base in LEARNED else _BASELINE_OPTIONS[base]
    unknown = sorted(set(options) - allowed)
    if unknown:
        hint = ", ".join(sorted(allowed)) or "none"
        raise ImpError(f"method {name!r}: unknown option(s) {', '.join(unknown)} for {base} (allowed: {hint})")


def parse_method(spec: Union[str, tuple[str, dict[str, Any]], MethodSpec]) -> MethodSpec:
    """A method from "imp", "nnrt:ratio=0.9", "imp:early_stop=false:pose_guided=false",
    or a (name, options) tuple such as ("imp-noearly", {"mode": "imp", "early_stop": False})."""
    if isinstance(spec, MethodSpec):
        name, base, options = spec.name, spec.base, dict(spec.options)
    elif isinstance(spec, str):
        name = spec.strip()
        base, *assignments = [part.strip() for part in name.split(":")]
        options = {}
        for assignment in assignments:
            key, sep, value = assignment.partition("=")
            if not sep or not key.strip():
                raise ImpError(f"method {spec!r}: expected option=value, got {assignment!r}")
            options[key.strip()] = parse_value(value)
    elif isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[1], dict):
        name, options = str(spec[0]), dict(spec[1])
        base = str(options.pop("mode", name))
    else:
        raise ImpError(f"cannot read a method from {spec!r}; give a name or a (name, options) tuple")
    base = base.lower()
    if base not in LEARNED + BASELINES:
        raise ImpError(f"method {name!r}: unknown method {base!r}; choose from {', '.join(LEARNED + BASELINES)}")
    _check_options(name, base, options)
    return MethodSpec(name=name, base=base, options=options)


def parse_methods(specs: Union[str, Iterable[Any]]) -> list[MethodSpec]:
    """parse_method for each (a string is a comma-separated list); a name may appear only once."""
    if isinstance(specs, str):
        specs = [part for part in specs.split(",") if part.strip()]
    methods = [parse_method(s) for s in specs]
    if not methods:
        raise ImpError("no methods to evaluate")
    names = [m.name for m in methods]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ImpError(f"method names must be unique: {', '.join(repeated)}")
    return methods


@dataclass
class Outcome:
    """What a method produced for one pair; R, t only when intrinsics were given."""

    matches: np.ndarray
    R: np.ndarray | None
    t: np.ndarray | None
    blocks: int
    time_s: float
    flags: list[str] = field(default_factory=list)


class LearnedMethod:
    """IMP or EIMP through the Matcher: its own loop, final estimate and timing."""

    def __init__(self, spec: MethodSpec, matcher: Matcher):
        self.spec = spec
        self.matcher = matcher

    def match(self, f0: Features, f1: Features, K0: np.ndarray | None, K1: np.ndarray | None) -> Outcome:
        result = self.matcher.match_features(f0, f1, K0, K1)
        return Outcome(result.matches, result.R, result.t, result.blocks_run, result.timing["match_s"], list(result.flags))


class BaselineMethod:
    """Mutual NN or NN + ratio test, then the Matcher's final geometry (``final_geometry``)."""

    def __init__(self, spec: MethodSpec, options: MatcherOptions, device: str):
        self.spec = spec
        self.options = options
        self.device = resolve_device(device)

    def _nearest_neighbours(self, f0: Features, f1: Features) -> np.ndarray:
        if self.spec.base == "mnn":
            matches, _ = mutual_nn(f0.descriptors, f1.descriptors, device=self.device)
        else:
            ratio = float(self.spec.options.get("ratio", 0.8))
            mutual = bool(self.spec.options.get("mutual", False))
            matches, _ = nn_ratio(f0.descriptors, f1.descriptors, ratio=ratio, mutual=mutual, device=self.device)
        return matches

    def match(self, f0: Features, f1: Features, K0: np.ndarray | None, K1: np.ndarray | None) -> Outcome:
        start = time.perf_counter()
        matches = self._nearest_neighbours(f0, f1)
        R = t = None
        flags: list[str] = []
        if K0 is not None and K1 is not None:
            x0, x1 = f0.keypoints[matches[:, 0]], f1.keypoints[matches[:, 1]]
            final = final_geometry(x0, x1, f0.image_size, f1.image_size, K0, K1, self.options)
            R, t, flags = final.geometry.R, final.geometry.t, final.flags
        return Outcome(matches, R, t, 0, time.perf_counter() - start, flags)


class LightGlueProcedure(BaselineMethod):
    """LightGlue's own procedure (`LightGlue.match_adaptive`: its confidence exit, its pruning, its
    match threshold; its defaults 0.95, 0.99, 0.1 unless the spec's options say otherwise) on our
    LightGlue network, then the estimator every baseline uses. Beside "imp:network=lightglue" it
    compares the two procedures on one network, the same features, estimator and scoring."""

    def __init__(self, spec: MethodSpec, options: MatcherOptions, device: str, network: LightGlue,
                 weights_path: Path):
        super().__init__(spec, options, device)
        self.network = network.to(self.device).eval()
        self.weights_path = weights_path
        self._layers = 0

    def _nearest_neighbours(self, f0: Features, f1: Features) -> np.ndarray:
        import torch

        def tensors(f: Features) -> tuple:
            return (torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None].to(self.device),
                    torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(self.device),
                    torch.tensor([f.image_size], dtype=torch.float32, device=self.device))

        found = self.network.match_adaptive(*tensors(f0), *tensors(f1), **self.spec.options)
        self._layers = found.layers
        return found.pairs.cpu().numpy().astype(np.int64).reshape(-1, 2)

    def match(self, f0: Features, f1: Features, K0: np.ndarray | None, K1: np.ndarray | None) -> Outcome:
        outcome = super().match(f0, f1, K0, K1)
        outcome.blocks = self._layers  # LightGlue's layers run, as the learned methods' blocks
        return outcome


Method = Union[LearnedMethod, BaselineMethod]


def network_of(method: Method) -> dict[str, Any] | None:
    """Which network and weights file a method ran (None: nearest neighbours, no network)."""
    if isinstance(method, LearnedMethod):
        path = method.matcher.weights_path
        return {"network": method.matcher.options.network_used, "weights": str(path) if path else "in-memory model"}
    if isinstance(method, LightGlueProcedure):
        return {"network": "lightglue", "weights": str(method.weights_path)}
    return None


def check_matcher_options(options: dict[str, Any]) -> None:
    unknown = sorted(set(options) - _LEARNED_OPTIONS)
    if unknown:
        raise ImpError(f"unknown matcher option(s): {', '.join(unknown)}")


def build_methods(
    specs: Sequence[MethodSpec],
    features: str,
    max_keypoints: int,
    resize: int | None,
    device: str,
    weights: PathLike | None,
    model: IMP | None,
    matcher_options: dict[str, Any],
) -> list[Method]:
    """A Matcher per learned method (options: the shared ones, then the method's own)."""
    shared: dict[str, Any] = dict(features=features, max_keypoints=max_keypoints, resize=resize, device=device)
    baseline_options = MatcherOptions(**shared, **matcher_options)
    methods: list[Method] = []
    for spec in specs:
        if spec.learned:
            options = {**matcher_options, **spec.options}
            matcher = Matcher(mode=spec.base, weights=weights, model=model, **shared, **options)
            methods.append(LearnedMethod(spec, matcher))
        elif spec.base == "lightglue":
            # The weights given are LightGlue's only where the learned methods run LightGlue too.
            given = weights if matcher_options.get("network") == "lightglue" else None
            path = find_lightglue_weights(features, given)
            network = load_lightglue(path, features=features)[0]
            methods.append(LightGlueProcedure(spec, baseline_options, device, network, path))
        else:
            methods.append(BaselineMethod(spec, baseline_options, device))
    return methods


def feature_extractor(
    methods: Sequence[Method], features: str, max_keypoints: int, resize: int | None, device: str,
    feature_weights: PathLike | None = None, colour: bool = False, detection_threshold: float | None = None,
) -> Callable[[Path], Features]:
    """The extraction every method shares: a Matcher's own when there is one.

    Baselines alone need no matcher weights, so they get the same extractor built the way
    the Matcher builds it.
    """
    for method in methods:
        if isinstance(method, LearnedMethod):
            return method.matcher.extract
    extractor = get_extractor(features, max_keypoints=max_keypoints, device=str(resolve_device(device)),
                              weights=feature_weights, colour=colour, detection_threshold=detection_threshold)
    return lambda path: extractor.extract(load_image(path, resize=resize, colour=wants_colour(extractor)))
