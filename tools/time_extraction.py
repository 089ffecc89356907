"""Time one feature extractor on one image, through the library, and save what it extracted.

    python tools/time_extraction.py IMAGE [--features aliked] [--runs 3] [--threads 2]
        [--keep-freed-memory] [--save OUT.npz]

A warm-up, then `--runs` timed extractions (1024 px, 2048 keypoints); prints one JSON line with
the times, the keypoint count and the peak RSS. To compare two versions of the code, run it
alternately with PYTHONPATH at a worktree of each (`git worktree add ../old REV`, then
`PYTHONPATH=../old/src python tools/time_extraction.py ...`) and compare the saved arrays.
`--keep-freed-memory` applies the allocator setting that the `imp` commands make
(`impcli.allocator`); without it glibc's defaults stay. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("image")
    parser.add_argument("--features", default="aliked")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--keep-freed-memory", action="store_true")
    parser.add_argument("--save", help="write keypoints, scores and descriptors of the last run (.npz)")
    args = parser.parse_args()
    if args.keep_freed_memory:
        from impcli.allocator import keep_freed_memory

        keep_freed_memory()
    import impcli
    from impcli.features import get_extractor
    from impcli.io.images import load_image

    torch.set_num_threads(args.threads)
    extractor = get_extractor(args.features, max_keypoints=2048)
    image = load_image(args.image, resize=1024)
    features = extractor.extract(image)
    times = []
    for _ in range(args.runs):
        start = time.perf_counter()
        features = extractor.extract(image)
        times.append(round(time.perf_counter() - start, 3))
    if args.save:
        np.savez(args.save, keypoints=features.keypoints, scores=features.scores, descriptors=features.descriptors)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps({"code": impcli.__file__, "features": args.features, "times": times,
                      "keypoints": len(features), "peak_rss_gb": round(peak, 2)}))


if __name__ == "__main__":
    main()
