"""The noise of an SfM score: remap a finished run with a random part of its matches left out.

    python tools/sfm_noise.py ../shared/data/sfm/Herz-Jesus-P8 runs/Herz-Jesus-P8/imp --drop 0.1 --draws 6

RUN is a folder that `imp eval --sfm --sfm-out` or `imp reconstruct` wrote (features.h5 and
matches.h5); SCENE holds images/ and cameras.txt. Each draw leaves out a fraction DROP of every
pair's verified matches (seeded), maps the rest with the true intrinsics as `imp eval --sfm`
does, and scores the cameras. The spread of relative-pose AUC@1 and of the camera-centre error
over the draws says how far two pipelines must differ on that scene before the difference means
something. --drop 0 reproduces the run's own score.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("run", type=Path)
    parser.add_argument("--drop", type=float, default=0.1)
    parser.add_argument("--draws", type=int, default=6)
    parser.add_argument("--threads", type=int, default=-1,
                        help="mapper threads (-1: all); 1 maps deterministically, as a run mapped with 1")
    args = parser.parse_args(argv)

    import numpy as np

    from impcli.batch import FEATURES_FILE, MATCHES_FILE, FeatureStore, MatchStore
    from impcli.io.colmap import ColmapImage, ColmapPair, write_colmap_database
    from impcli.reconstruction import MapperOptions, map_database, score_reconstruction
    from impcli.reconstruction.cameras import assign_cameras, camera_priors, shares_camera
    from impcli.reconstruction.evaluate import read_truth

    truth, known = read_truth(args.scene)
    features, matches = FeatureStore.open(args.run / FEATURES_FILE), MatchStore.open(args.run / MATCHES_FILE)
    names = [name for name in sorted(truth) if name in features]
    keypoints = {name: features.read(name) for name in names}
    stored = [(a, b, matches.read(a, b)) for a, b in matches.pairs()]
    priors = camera_priors(args.scene / "images", names, known=known)
    images = [ColmapImage(n, keypoints[n].image_size, keypoints[n].keypoints, known[n]) for n in names]

    auc1, centre = [], []
    for seed in range(args.draws):
        rng = np.random.default_rng(seed)
        pairs = [ColmapPair(a, b, r["matches"], r["inliers"] & (rng.random(len(r["inliers"])) >= args.drop),
                            F=r["F"], E=r["E"], R=r["R"], t=r["t"]) for a, b, r in stored]
        with tempfile.TemporaryDirectory(prefix="imp-sfm-noise-") as work:
            database = Path(work) / "database.db"
            write_colmap_database(database, images, pairs)
            assign_cameras(database, priors, shares_camera("auto", priors))
            result = map_database(database, args.scene / "images", work, MapperOptions(refine_intrinsics=False, threads=args.threads))
        score = score_reconstruction(result.poses, truth)
        auc1.append(100 * score.auc[0])
        centre.append(100 * score.median_centre_error)
        print(f"draw {seed}: AUC@1 {auc1[-1]:.1f}, centre error {centre[-1]:.3f} cm, {result.points} points", flush=True)
    print(f"AUC@1 {np.mean(auc1):.2f} +- {np.std(auc1):.2f}, centre error {np.mean(centre):.3f} +- {np.std(centre):.3f} cm "
          f"({args.draws} draws, {args.drop:.0%} of the matches left out)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
