"""The batch engine: many pairs, features cached once per image, resumable, in hloc's spirit.

    from impcli import Matcher
    from impcli.batch import extract, match

    matcher = Matcher(mode="eimp")
    features = extract("scene/", "pairs.txt", "out/", matcher)           # out/features.h5
    matches = match("pairs.txt", features, "out/", matcher, images="scene/")  # out/matches.h5

`run_batch` does both as `imp batch` does, `export_colmap` writes a COLMAP database from the
results. Modules: `pairs` (which pairs and images, and their file names), `stores` (the HDF5
files, read and written one image or pair at a time), `runner` (the stages and the failure
log), `lock` (one run per output folder), `colmap` (the export).
"""

from __future__ import annotations

from .colmap import export_colmap
from .lock import output_lock
from .pairs import as_entries, image_names, image_path, pair_filename
from .runner import (
    FAILURES_FILE,
    FEATURES_FILE,
    MATCHES_FILE,
    BatchCounts,
    FailureLog,
    NoProgress,
    Progress,
    extract,
    match,
    run_batch,
)
from .stores import FeatureStore, MatchStore

__all__ = [
    "FAILURES_FILE", "FEATURES_FILE", "MATCHES_FILE", "BatchCounts", "FailureLog", "FeatureStore", "MatchStore",
    "NoProgress", "Progress", "as_entries", "export_colmap", "extract", "image_names", "image_path", "match",
    "output_lock", "pair_filename", "run_batch",
]
