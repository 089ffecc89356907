"""How far apart are reconstructions of one scene, from each other and from its ground truth?

    python tools/sfm_agreement.py ../shared/data/sfm/fountain-P11 runs/fountain-P11/{imp,colmap}/model --ba-from-truth

SCENE holds images/ and cameras.txt; each MODEL is a COLMAP model folder (`imp eval --sfm
--sfm-out` writes OUT/scene/method/model). For every model, and for every two of them, the
relative-pose AUC@1 and mean pair error (the max of the rotation and translation-direction
errors over all pairs of shared images), the first model of a pair playing the ground truth's
part, and against the truth the median camera-centre error (in its units). Two pipelines that agree with each other far better
than either agrees with the truth share most of their error against it: that part no matcher
removes, whatever it does.

--ba-from-truth moves each model's cameras onto the true poses, re-triangulates its tracks
there, and bundle-adjusts poses and points again (intrinsics fixed, as `imp eval --sfm` maps):
if the cameras come back to the mapped ones, the model is its tracks' own least-squares
optimum, and its distance to the truth lies in the tracks, not in the mapper.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path


def _mean_pair_error(score) -> float:
    errors = [e for e in score.pair_errors.values() if math.isfinite(e)]
    return sum(errors) / len(errors) if errors else math.inf


def _line(label: str, score, centres: bool = True) -> str:
    """AUC@1, the mean pair error and, against the truth (whose units it is in), the centre error."""
    text = f"{label}: AUC@1 {100 * score.auc[0]:.1f}, mean pair error {_mean_pair_error(score):.4f} deg"
    return text + (f", median centre error {score.median_centre_error:.4g}" if centres else "")


def adjusted_from_truth(model: Path, truth: dict) -> dict:
    """The poses bundle adjustment finds for `model`'s tracks when it starts at the true cameras."""
    import numpy as np
    import pycolmap

    from impcli.reconstruction.mapping import model_poses

    reconstruction = pycolmap.Reconstruction(str(model))
    for image in reconstruction.images.values():
        pose = truth[image.name]
        image.frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(pose.R, float)),
                                                      np.asarray(pose.t, float))
    for point in reconstruction.points3D.values():
        rows = []
        for element in point.track.elements:
            image = reconstruction.images[element.image_id]
            P = reconstruction.cameras[image.camera_id].calibration_matrix() @ image.cam_from_world().matrix()
            x, y = image.points2D[element.point2D_idx].xy
            rows += [x * P[2] - P[0], y * P[2] - P[1]]
        X = np.linalg.svd(np.asarray(rows))[2][-1]
        point.xyz = X[:3] / X[3]
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.print_summary = False
    pycolmap.bundle_adjustment(reconstruction, options)
    return model_poses(reconstruction)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("models", type=Path, nargs="+")
    parser.add_argument("--ba-from-truth", action="store_true")
    args = parser.parse_args(argv)

    import pycolmap

    from impcli.reconstruction import score_reconstruction
    from impcli.reconstruction.evaluate import read_truth
    from impcli.reconstruction.mapping import model_poses

    truth, _ = read_truth(args.scene)
    poses = {model: model_poses(pycolmap.Reconstruction(str(model))) for model in args.models}
    for model in args.models:
        print(_line(f"{model} against the truth", score_reconstruction(poses[model], truth)))
    for first, second in itertools.combinations(args.models, 2):
        shared = {name: pose for name, pose in poses[first].items() if name in truth}
        print(_line(f"{second} against {first}", score_reconstruction(poses[second], shared), False))
    if args.ba_from_truth:
        for model in args.models:
            adjusted = adjusted_from_truth(model, truth)
            print(_line(f"{model} adjusted from the truth, against the truth", score_reconstruction(adjusted, truth)))
            mapped = {name: pose for name, pose in poses[model].items() if name in truth}
            print(_line(f"{model} adjusted from the truth, against the mapped model",
                        score_reconstruction(adjusted, mapped), False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
