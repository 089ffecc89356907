"""Reconstruction: from a folder of photos to cameras and 3D points, scored against ground truth.

    from impcli.reconstruction import reconstruct
    run = reconstruct("photos/", "out/", {"mode": "eimp"}, pairs="retrieval:20")
    run.mapping.registered, run.mapping.points        # OUT/model, OUT/summary.json

Modules: `pairs` (which pairs to match) and `retrieval` (VLAD on the features), `cameras`
(intrinsics and their sharing), `mapping` (pycolmap's mappers on a COLMAP database: the
step other jobs call on their own databases), `pipeline` (the whole run), `scoring`
(poses against ground truth), `colmap_baseline` (COLMAP's own SIFT pipeline) and
`evaluate` (both, scored, on scene folders). pycolmap is needed from the database on.
"""

from __future__ import annotations

from .mapping import MAPPERS, MapperOptions, MappingResult, map_database, read_model_poses, triangulate_database
from .pairs import PairsSpec, exhaustive_pairs, make_pairs, parse_pairs_spec, retrieval_recall, sequential_pairs
from .pipeline import CameraOptions, ReconstructionRun, reconstruct, verified_inliers
from .scoring import CameraPose, ReconstructionScore, score_reconstruction

__all__ = [
    "MAPPERS", "CameraOptions", "CameraPose", "MapperOptions", "MappingResult", "PairsSpec", "ReconstructionRun",
    "ReconstructionScore", "exhaustive_pairs", "make_pairs", "map_database", "parse_pairs_spec", "read_model_poses", "triangulate_database",
    "reconstruct", "retrieval_recall", "score_reconstruction", "sequential_pairs", "verified_inliers",
]
