"""How precise a reconstruction's matches are: Sampson error of a COLMAP database's verified
matches under the ground-truth epipolar geometry of a scene.

    python tools/match_precision.py ../shared/data/sfm/Herz-Jesus-P8 runs/Herz-Jesus-P8/imp/database.db

SCENE holds cameras.txt (`name fx fy cx cy R(9) t(3)`, world-to-camera); DATABASE is any COLMAP
database with two-view geometries (ours, from `imp reconstruct` or `imp eval --sfm --sfm-out`,
or COLMAP's own). Prints, per database, how many verified matches there are and which share of
them lies within 0.5 and 1 pixel of the true epipolar lines, and beyond 2 and 4.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("databases", nargs="+", type=Path)
    args = parser.parse_args(argv)

    import numpy as np

    from impcli.datasets.scenes import read_cameras
    from impcli.geometry.epipolar import essential_from_pose, fundamental_from_essential, sampson_distance
    from impcli.io.colmap import COLMAP_OFFSET
    from impcli.reconstruction.mapping import import_pycolmap

    pycolmap = import_pycolmap()
    cameras = read_cameras(args.scene / "cameras.txt")
    for path in args.databases:
        db = pycolmap.Database.open(str(path))
        try:
            names = {image.image_id: image.name for image in db.read_all_images()}
            keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) - COLMAP_OFFSET for i in names}
            pair_ids, geometries = db.read_two_view_geometries()
        finally:
            db.close()
        errors = []
        for pair_id, geometry in zip(pair_ids, geometries):
            i, j = pycolmap.pair_id_to_image_pair(pair_id)
            matches = geometry.inlier_matches
            if len(matches) == 0 or names[i] not in cameras or names[j] not in cameras:
                continue
            (K0, R0, t0), (K1, R1, t1) = cameras[names[i]], cameras[names[j]]
            R = R1 @ R0.T
            F = fundamental_from_essential(essential_from_pose(R, t1 - R @ t0), K0, K1)
            x0, x1 = keypoints[i][matches[:, 0]], keypoints[j][matches[:, 1]]
            errors.append(np.sqrt(sampson_distance(F, x0, x1)))
        e = np.concatenate(errors) if errors else np.zeros(0)
        if len(e) == 0:
            print(f"{path}: no verified matches between images of the scene")
            continue
        print(f"{path}: {len(e):,} verified matches, median {np.median(e):.3f} px; "
              f"under 0.5 px {np.mean(e < 0.5):.1%}, under 1 px {np.mean(e < 1):.1%}, "
              f"over 2 px {np.mean(e > 2):.2%}, over 4 px {np.mean(e > 4):.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
