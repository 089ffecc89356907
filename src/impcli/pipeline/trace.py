"""The loop's trace: one typed entry per block run, then one for pose-guided matching.

`to_dict` gives the JSON form a result file holds (`MatchResult.to_dict`); `entry_from_dict`
reads it back (`imp viz`, the batch's HDF5 store). A key the loop did not fill (a block that
matched nothing, or estimated no pose) is absent from the JSON, not null.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Union

#: The JSON name of the pose-guided entry's "stage".
POSE_GUIDED = "pose_guided"


@dataclass
class BlockEntry:
    """One block: the keypoints it ran on and what came of it.

    matches: mutual matches after it (None where nothing read them, so it made none);
    inliers: of its pose estimate (0 when RANSAC failed; None: no estimate);
    pose_change_deg: max(rotation, translation) change since the previous estimate (None: no test).
    """

    block: int  # 1-based
    keypoints0: int
    keypoints1: int
    matches: int | None = None
    inliers: int | None = None
    pose_change_deg: float | None = None
    time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"block": self.block, "keypoints0": self.keypoints0, "keypoints1": self.keypoints1}
        for key in ("matches", "inliers", "pose_change_deg"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        d["time_s"] = self.time_s
        return d


@dataclass
class PoseGuidedEntry:
    """Pose-guided matching: the block whose pose gated it, and the matches it gave."""

    gated_by_block: int
    matches: int
    time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"stage": POSE_GUIDED, "gated_by_block": self.gated_by_block, "matches": self.matches,
                "time_s": self.time_s}


TraceEntry = Union[BlockEntry, PoseGuidedEntry]


def entry_from_dict(d: dict[str, Any]) -> TraceEntry:
    """Inverse of `to_dict`; KeyError, TypeError or ValueError for what no entry writes."""
    if "block" in d:
        return BlockEntry(int(d["block"]), int(d["keypoints0"]), int(d["keypoints1"]),
                          _optional(d, "matches", int), _optional(d, "inliers", int),
                          _optional(d, "pose_change_deg", float), float(d.get("time_s") or 0.0))
    if d.get("stage") == POSE_GUIDED:
        return PoseGuidedEntry(int(d["gated_by_block"]), int(d["matches"]), float(d.get("time_s") or 0.0))
    raise ValueError(f"a trace entry has neither a block nor the stage {POSE_GUIDED!r}: {sorted(d)}")


def _optional(d: dict[str, Any], key: str, kind: type) -> Any:
    return None if d.get(key) is None else kind(d[key])


def trace_from_dicts(entries: list[dict[str, Any]]) -> list[TraceEntry]:
    return [entry_from_dict(d) for d in entries]


def trace_to_dicts(entries: list[TraceEntry]) -> list[dict[str, Any]]:
    return [e.to_dict() for e in entries]
