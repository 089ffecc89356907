"""Training labels for real photographs from a teacher: LightGlue's matches of impcli's ALIKED features.

    python tools/teacher_labels.py PHOTOS OUT [--max-keypoints 1024] [--min-inliers 50]

PHOTOS holds one folder per scene (as ../shared/data/photos). Each folder's images, sorted by
name, are paired with their neighbours (1, 2, 3 and 5 apart in folders of up to 30 images; 1 and
3 apart in larger ones, whose neighbours are close). For each pair the teacher (LightGlue's
MegaDepth-trained ALIKED model, `tools/lightglue_reference.py`, with its early stop and no point
pruning, so that its assignment covers every keypoint) matches the two images; a calibrated pose
is fitted to its matches (MAGSAC++ and a refit, 1 px) with intrinsics guessed from the image
size (impcli's `default_intrinsics`: focal 1.2 x the long side; the photos carry no
calibration). Labels, in impcli's cache format (`impcli.datasets.cache`), one shard per scene
folder:

- matches: the teacher's matches within 2 px (Sampson) of that pose;
- unmatched: keypoints the teacher left unmatched with a dustbin probability above 0.8;
- everything else is ignored by the loss.

A pair is kept when both images have 600 keypoints, the teacher 60 matches, and at least
`--min-inliers` of them are RANSAC inliers of the pose and within 2 px of it. The pose's F is the training target
of the pose terms. `imp train --data OUT` reads it like any cache. A rerun skips the folders
done (a `done_<folder>` marker each).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import lightglue_reference as reference  # noqa: E402

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MATCH_PX = 2.0
DUSTBIN = 0.8
MIN_KEYPOINTS = 600  # a training sample takes 512 from each image
MIN_TEACHER_MATCHES = 60


def neighbour_pairs(count: int) -> list[tuple[int, int]]:
    """Index pairs of a folder of `count` images sorted by name."""
    gaps = (1, 2, 3, 5) if count <= 30 else (1, 3)
    return [(i, i + g) for i in range(count) for g in gaps if i + g < count]


class Teacher:
    """LightGlue with a hook that keeps the assignment matrix of the last layer it ran."""

    def __init__(self) -> None:
        self.model = reference.load_lightglue(depth_confidence=0.95)
        self.assignment: torch.Tensor | None = None
        for head in self.model.log_assignment:
            head.register_forward_hook(self._keep)

    def _keep(self, module, inputs, output) -> None:
        self.assignment = output[0][0].exp()

    def __call__(self, f0, f1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Matches (M, 2) and each keypoint's dustbin probability, per image."""
        matches, _ = reference.lightglue_matches(self.model, f0, f1)
        p = self.assignment.numpy()
        n0, n1 = len(f0), len(f1)
        return matches, p[:n0, n1], p[n0, :n1]


def label_pair(teacher: Teacher, f0, f1, min_inliers: int) -> dict | None:
    """A cache record of one pair, or None when the teacher's geometry is too weak."""
    from impcli.geometry.epipolar import essential_from_pose, fundamental_from_essential, sampson_distance
    from impcli.geometry.pose import default_intrinsics
    from impcli.pipeline.geometry import estimate_pose

    matches, dustbin0, dustbin1 = teacher(f0, f1)
    if len(matches) < max(min_inliers, MIN_TEACHER_MATCHES):
        return None
    K0, K1 = default_intrinsics(*f0.image_size), default_intrinsics(*f1.image_size)
    x0, x1 = f0.keypoints[matches[:, 0]], f1.keypoints[matches[:, 1]]
    pose = estimate_pose(x0, x1, f0.image_size, f1.image_size, K0, K1, 1.0, 0.9999, refine=True).geometry
    if pose.R is None or pose.inliers is None or pose.inliers.sum() < min_inliers:
        return None
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64).reshape(3)
    F = fundamental_from_essential(essential_from_pose(R, t), K0, K1)
    good = matches[sampson_distance(F, x0, x1) < MATCH_PX**2]
    if len(good) < min_inliers:
        return None
    matched0 = np.zeros(len(f0), bool)
    matched0[matches[:, 0]] = True
    matched1 = np.zeros(len(f1), bool)
    matched1[matches[:, 1]] = True
    return {"f0": f0, "f1": f1, "K0": K0, "K1": K1, "R": R, "t": t, "matches": good.astype(np.int64),
            "unmatched0": ~matched0 & (dustbin0 > DUSTBIN), "unmatched1": ~matched1 & (dustbin1 > DUSTBIN)}


def main() -> None:
    from impcli.datasets.cache import CACHE_VERSION, check_spec, shard_name, write_shard
    from impcli.features import get_extractor
    from impcli.io.images import load_image

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("photos", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--min-inliers", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    check_spec(args.out, {"source": "teacher:lightglue-aliked", "max_keypoints": args.max_keypoints,
                          "resize": 1024, "extractor": "aliked", "version": CACHE_VERSION})
    extractor = get_extractor("aliked", max_keypoints=args.max_keypoints)
    teacher = Teacher()
    index = sum(int(p.stem.rsplit("_", 1)[1]) for p in args.out.glob("shard_*.npz"))
    start = time.perf_counter()
    for folder in sorted(p for p in args.photos.iterdir() if p.is_dir()):
        if (args.out / f"done_{folder.name}").exists():
            continue
        images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        features = [extractor.extract(load_image(p, resize=1024)) for p in images]
        records = []
        for i, j in neighbour_pairs(len(images)):
            if min(len(features[i]), len(features[j])) < MIN_KEYPOINTS:
                continue
            record = label_pair(teacher, features[i], features[j], args.min_inliers)
            if record is not None:
                records.append({"seed": index + len(records), "kind": folder.name[:16], **record})
        if records:
            write_shard(args.out / shard_name(index, len(records)), records)
            index += len(records)
        (args.out / f"done_{folder.name}").touch()
        print(f"{folder.name}: {len(records)} of {len(neighbour_pairs(len(images)))} pairs kept, "
              f"{time.perf_counter() - start:.0f} s", flush=True)
    print(json.dumps({"pairs": index}))


if __name__ == "__main__":
    main()
