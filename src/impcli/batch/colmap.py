"""A batch's results as a COLMAP database: the glue between the stores and the writer.

The database itself is written by :mod:`impcli.io.colmap` (pycolmap), which knows nothing of
the stores; this module reads the features and matches of the finished pairs and hands them over.
"""

from __future__ import annotations

import os
from typing import Any, Iterator

from ..io.colmap import ColmapImage, ColmapPair, import_pycolmap, write_colmap_database
from .pairs import PairsLike, as_entries, image_names
from .stores import FeatureStore, MatchStore, check_match_indices


def export_colmap(database: str | os.PathLike[str], pairs: PairsLike, features: str | os.PathLike[str],
                  matches: str | os.PathLike[str]) -> tuple[int, int]:
    """Write the COLMAP database from what features.h5 and matches.h5 hold for these pairs.

    Pairs that are not complete (failed, or not run yet) are left out, with intrinsics taken
    from the pairs where given. Returns the numbers of images and pairs written.
    """
    import_pycolmap()  # fail before reading anything when pycolmap is missing
    feature_store, match_store = FeatureStore.open(features), MatchStore.open(matches)
    done = [e for e in as_entries(pairs) if e.name0 != e.name1 and match_store.is_complete(e.name0, e.name1)]
    intrinsics: dict[str, Any] = {}
    for entry in done:
        for name, K in ((entry.name0, entry.K0), (entry.name1, entry.K1)):
            if K is not None:
                intrinsics.setdefault(name, K)

    counts: dict[str, int] = {}

    def images() -> Iterator[ColmapImage]:
        for name in image_names(done):
            f = feature_store.read(name)
            counts[name] = len(f)
            yield ColmapImage(name, f.image_size, f.keypoints, intrinsics.get(name))

    def matched_pairs() -> Iterator[ColmapPair]:
        for entry in done:
            m = match_store.read(entry.name0, entry.name1)
            # COLMAP trusts the indices; out of range, they would be a database of wrong matches.
            check_match_indices(m["matches"], (counts[entry.name0], counts[entry.name1]),
                                f"{matches}: {entry.name0} {entry.name1}")
            yield ColmapPair(entry.name0, entry.name1, m["matches"], m["inliers"], m["F"], m["E"], m["R"], m["t"])

    return write_colmap_database(database, images(), matched_pairs())
