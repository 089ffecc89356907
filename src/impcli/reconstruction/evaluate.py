"""`imp eval --sfm`: reconstruct scene folders with each method and score them against the truth.

A scene folder holds `images/` and `cameras.txt` (`name fx fy cx cy R(9) t(3)`,
world-to-camera, as :func:`impcli.datasets.scenes.read_cameras` reads it). Every method gets
the same cameras (the true intrinsics, kept fixed, or with ``intrinsics="estimated"`` none:
COLMAP's guess, refined; one shared camera where all images agree) and the same mapper; the
methods differ in features and matching only. Methods: `imp` and `eimp` (our
pipeline, :func:`.pipeline.reconstruct`) and `colmap` (:mod:`.colmap_baseline`).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ImpError
from ..datasets.scenes import read_cameras
from .mapping import MapperOptions
from .pipeline import CameraOptions, ReconstructionRun, reconstruct
from .scoring import AUC_THRESHOLDS_DEG, CameraPose, ReconstructionScore, score_reconstruction

SFM_METHODS = ("imp", "eimp", "colmap")
#: Where the cameras' intrinsics come from in an SfM evaluation.
SFM_INTRINSICS = ("known", "estimated")


@dataclass
class SfmRow:
    """One method on one scene: the scores and what the model holds."""

    scene: str
    method: str
    score: ReconstructionScore | None
    points: int
    track_length: float
    time_s: float
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "method": self.method, "error": self.error,
                **(self.score.to_dict() if self.score else {}),
                "points": self.points, "mean_track_length": self.track_length, "time_s": self.time_s}


def read_truth(scene: Path) -> tuple[dict[str, CameraPose], dict[str, Any]]:
    """The ground-truth poses and intrinsics of a scene folder."""
    if not (scene / "images").is_dir():
        raise ImpError(f"{scene}: no images/ folder (an SfM scene holds images/ and cameras.txt)")
    cameras = read_cameras(scene / "cameras.txt")
    if not cameras:
        raise ImpError(f"{scene / 'cameras.txt'}: no cameras")
    missing = [name for name in cameras if not (scene / "images" / name).is_file()]
    if missing:
        raise ImpError(f"{scene / 'cameras.txt'}: {missing[0]} is not in {scene / 'images'}")
    return ({name: CameraPose(R, t) for name, (K, R, t) in cameras.items()},
            {name: K for name, (K, R, t) in cameras.items()})


def parse_sfm_methods(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in methods if m not in SFM_METHODS]
    if unknown or not methods:
        raise ImpError(f"--sfm methods are {', '.join(SFM_METHODS)}; got {text!r}")
    return methods


def run_method(method: str, images: Path, out: Path, cameras: CameraOptions, mapper: MapperOptions,
               matcher: Mapping[str, Any], pairs: str, progress: Any = None) -> ReconstructionRun:
    """One reconstruction by `method` into `out`."""
    if method == "colmap":
        from .colmap_baseline import colmap_reconstruct

        return colmap_reconstruct(images, out, cameras=cameras, mapper=mapper)
    return reconstruct(images, out, {**matcher, "mode": method}, pairs=pairs, cameras=cameras, mapper=mapper,
                       progress=progress)


def evaluate_sfm(scenes: Sequence[str | Path], methods: Sequence[str] = SFM_METHODS, *,
                 matcher: Mapping[str, Any] | None = None, pairs: str = "exhaustive",
                 mapper: MapperOptions = MapperOptions(), out: str | Path | None = None,
                 intrinsics: str = "known", on_start: Callable[[str, str], None] | None = None, progress: Any = None) -> list[SfmRow]:
    """Rows for every scene and method; models go under OUT/scene/method (a temporary folder
    when OUT is None). A method that reconstructs nothing gets a row with its error."""
    if intrinsics not in SFM_INTRINSICS:
        raise ImpError(f"intrinsics must be one of {', '.join(SFM_INTRINSICS)}, got {intrinsics!r}")
    rows: list[SfmRow] = []
    with tempfile.TemporaryDirectory(prefix="imp-sfm-") as scratch:
        root = Path(out) if out is not None else Path(scratch)
        for scene in map(Path, scenes):
            truth, true_K = read_truth(scene)
            cameras = CameraOptions(mode="auto", known=true_K if intrinsics == "known" else None)
            for method in methods:
                if on_start:
                    on_start(scene.name, method)
                try:
                    run = run_method(method, scene / "images", root / scene.name / method, cameras, mapper,
                                     dict(matcher or {}), pairs, progress)
                except ImpError as exc:
                    rows.append(SfmRow(scene.name, method, score_reconstruction({}, truth), 0, math.nan, math.nan, str(exc)))
                    continue
                rows.append(SfmRow(scene.name, method, score_reconstruction(run.mapping.poses, truth),
                                   run.mapping.points, run.mapping.mean_track_length, run.total_s))
    return rows


def print_sfm_table(rows: Sequence[SfmRow], console: Any) -> None:
    """One rich table per scene."""
    from rich.table import Table

    for scene in dict.fromkeys(row.scene for row in rows):
        auc = " / ".join(f"{t:g}" for t in AUC_THRESHOLDS_DEG)
        table = Table(title=f"{scene}: reconstruction against ground truth")
        for column in ("method", "registered", f"AUC @{auc} deg", "mAA @1..10", "centre error",
                       "3D points", "track length", "time"):
            table.add_column(column, justify="left" if column == "method" else "right")
        for row in (r for r in rows if r.scene == scene):
            s = row.score
            assert s is not None
            centre = "-" if math.isinf(s.median_centre_error) else f"{s.median_centre_error * 100:.2f} cm"
            table.add_row(
                row.method, f"{s.registered} / {s.images}", " / ".join(f"{100 * a:.1f}" for a in s.auc),
                f"{100 * s.maa:.1f}", centre, f"{row.points:,}",
                "-" if math.isnan(row.track_length) else f"{row.track_length:.2f}",
                "-" if math.isnan(row.time_s) else f"{row.time_s:.1f} s",
            )
        console.print(table)
        for row in (r for r in rows if r.scene == scene and r.error):
            console.print(f"{row.method}: {row.error}")
