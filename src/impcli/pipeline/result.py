"""The result of matching one image pair, and its JSON form."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .trace import BlockEntry, PoseGuidedEntry, TraceEntry, trace_from_dicts, trace_to_dicts


def _list(a: np.ndarray | None) -> Any:
    return None if a is None else np.asarray(a).tolist()


@dataclass
class MatchResult:
    """Matches and two-view geometry. Every coordinate is in ORIGINAL image pixels.

    matches: (M, 2) int indices into keypoints0 / keypoints1; scores: (M,) float;
    inliers: (M,) bool from the final robust estimate (all False when there is none).
    F, E, R, t: numpy arrays, or None where unknown (E, R, t need intrinsics).
    iterations: the loop's trace (`pipeline.trace`): a BlockEntry per block run, then a
    PoseGuidedEntry where pose-guided matching ran. flags: warnings a user should see
    (e.g. "no_pose", "few_keypoints", "degenerate:zero_baseline"); reasons: a sentence for
    the flags that need one (flag -> text). timing: seconds per stage.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray
    image_size0: tuple[int, int]
    image_size1: tuple[int, int]
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    iterations: list[TraceEntry] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    paths: tuple[str | None, str | None] = (None, None)

    @property
    def num_matches(self) -> int:
        return int(len(self.matches))

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def blocks(self) -> list[BlockEntry]:
        """The trace's block entries (the pose-guided entry left out)."""
        return [entry for entry in self.iterations if isinstance(entry, BlockEntry)]

    @property
    def blocks_run(self) -> int:
        """How many network blocks ran (pose-guided matching is not one)."""
        return len(self.blocks)

    @property
    def pose_guided(self) -> bool:
        """Did pose-guided matching run?"""
        return any(isinstance(entry, PoseGuidedEntry) for entry in self.iterations)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary (numpy arrays become lists, unknowns None)."""
        from .. import __version__

        return {
            "version": __version__,
            "images": [
                {"path": self.paths[0], "width": self.image_size0[0], "height": self.image_size0[1]},
                {"path": self.paths[1], "width": self.image_size1[0], "height": self.image_size1[1]},
            ],
            "keypoints0": _list(self.keypoints0),
            "keypoints1": _list(self.keypoints1),
            "matches": _list(self.matches),
            "scores": _list(self.scores),
            "inliers": _list(self.inliers),
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "F": _list(self.F),
            "E": _list(self.E),
            "R": _list(self.R),
            "t": _list(self.t),
            "iterations": trace_to_dicts(self.iterations),
            "flags": list(self.flags),
            "reasons": dict(self.reasons),
            "timing": dict(self.timing),
            "config": dict(self.config),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "MatchResult":
        """Inverse of to_dict (used by `imp viz` and tests)."""

        def arr(x, dtype, shape):
            if x is None or len(x) == 0:
                return np.zeros(tuple(0 if n == -1 else n for n in shape), dtype)
            return np.asarray(x, dtype).reshape(shape)

        def opt(x):
            return None if x is None else np.asarray(x, np.float64)

        im0, im1 = d["images"]
        return MatchResult(
            keypoints0=arr(d["keypoints0"], np.float32, (-1, 2)),
            keypoints1=arr(d["keypoints1"], np.float32, (-1, 2)),
            matches=arr(d["matches"], np.int64, (-1, 2)),
            scores=arr(d["scores"], np.float32, (-1,)),
            inliers=arr(d["inliers"], bool, (-1,)),
            image_size0=(int(im0["width"]), int(im0["height"])),
            image_size1=(int(im1["width"]), int(im1["height"])),
            F=opt(d.get("F")),
            E=opt(d.get("E")),
            R=opt(d.get("R")),
            t=opt(d.get("t")),
            iterations=trace_from_dicts(d.get("iterations", [])),
            flags=list(d.get("flags", [])),
            reasons=dict(d.get("reasons", {})),
            timing=dict(d.get("timing", {})),
            config=dict(d.get("config", {})),
            paths=(im0.get("path"), im1.get("path")),
        )


def check_result(result: MatchResult) -> None:
    """ImpError (one line) unless every array of `result` fits the others.

    A result read from a file may have been edited or truncated; a plot or an export of it
    must not fail half-way with an IndexError.
    """
    from ..errors import ImpError

    for name in ("keypoints0", "keypoints1"):
        points = getattr(result, name)
        if points.ndim != 2 or points.shape[1] != 2:
            raise ImpError(f"{name} must be a list of (x, y) pairs, got shape {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ImpError(f"{name} holds NaN or infinite coordinates")
    for name, size in (("image_size0", result.image_size0), ("image_size1", result.image_size1)):
        if min(size) < 1:
            raise ImpError(f"{name} must be positive, got {size[0]}x{size[1]}")
    m = result.matches
    if m.ndim != 2 or m.shape[1] != 2:
        raise ImpError(f"matches must be a list of index pairs, got shape {m.shape}")
    for column, points in ((0, result.keypoints0), (1, result.keypoints1)):
        if len(m) and (m[:, column].min() < 0 or m[:, column].max() >= len(points)):
            raise ImpError(f"match indices into keypoints{column} must lie in 0..{len(points) - 1}, "
                           f"got {m[:, column].min()}..{m[:, column].max()}")
    for name in ("scores", "inliers"):
        values = getattr(result, name)
        if values.shape != (len(m),):
            raise ImpError(f"{name} must hold one value per match ({len(m)}), got shape {values.shape}")
    for name, shape in (("F", (3, 3)), ("E", (3, 3)), ("R", (3, 3)), ("t", (3,))):
        value = getattr(result, name)
        if value is not None and (value.shape != shape or not np.all(np.isfinite(value))):
            raise ImpError(f"{name} must be a finite {'x'.join(map(str, shape))} array, got shape {value.shape}")
    _check_trace(result)


def _check_trace(result: MatchResult) -> None:
    """The trace, flags and image paths: the types the plot and the titles read."""
    from ..errors import ImpError

    for number, entry in enumerate(result.iterations):
        if not isinstance(entry, (BlockEntry, PoseGuidedEntry)):
            raise ImpError(f"iterations[{number}] is not a trace entry but a {type(entry).__name__}")
    if not all(isinstance(flag, str) for flag in result.flags):
        raise ImpError("flags must be a list of strings")
    if not all(path is None or isinstance(path, str) for path in result.paths):
        raise ImpError("images[].path must be a string or null")

