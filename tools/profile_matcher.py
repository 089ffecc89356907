"""Where the matcher's time goes: torch.profiler over one pair, with the arithmetic of its attention.

    python tools/profile_matcher.py [--mode eimp] [--keypoints 2048] [--threads 2] [--rows 12] [--glibc-defaults]

The pair is `imp bench`'s (the bundled example pair enlarged 1.5x, the top-N keypoints by
score). It prints the per-block keypoint counts and times of three warm runs, the operators
that took the most time in a fourth, profiled, run, and the floating-point operations of the
attention products (q k^T once per layer and image, A v once per message pass), so that the
time of the batched products can be read as a rate (the matrix-vector products of Sinkhorn,
also `aten::bmm`, counted apart), and the profiler's own count of all the products' operations
(a floor for the pair at a given rate). Run it on a quiet machine.

Like the `imp` commands, it first has glibc keep freed memory for reuse
(`impcli.allocator.keep_freed_memory`; `--glibc-defaults` leaves malloc as it is), so that the
page faults of memory a process touches for the first time are not read as the time of the
operator that happens to touch it.
"""

from __future__ import annotations

import argparse
import statistics


def attention_flops(blocks: list[tuple[int, int]], dim: int, passes: int = 2) -> float:
    """Multiply-adds x 2 of q k^T and `passes` A v products per attention matrix: per block, the
    self matrices n0 x n0 and n1 x n1 and the cross matrices n0 x n1 and n1 x n0; `dim` is the
    network width (all heads together: the descriptor size)."""
    per_entry = 2 * dim * (1 + passes)
    return float(sum(per_entry * (n0 * n0 + n1 * n1 + 2 * n0 * n1) for n0, n1 in blocks))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mode", default="eimp", choices=["imp", "eimp"])
    parser.add_argument("--keypoints", type=int, default=2048)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rows", type=int, default=12)
    parser.add_argument("--glibc-defaults", action="store_true",
                        help="leave glibc's malloc as it is (the imp commands keep freed memory)")
    args = parser.parse_args(argv)
    if not args.glibc_defaults:
        from impcli.allocator import keep_freed_memory

        keep_freed_memory()

    import cv2
    import torch
    from torch.profiler import profile

    from impcli.evaluation.benchmark import default_pair, top_n
    from impcli.io.images import load_image
    from impcli.pipeline.matcher import Matcher

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    matcher = Matcher(max_keypoints=8192, resize=None, threads=args.threads, mode=args.mode)

    def load(path):
        image = load_image(path, resize=None)
        gray = cv2.resize(image.gray, None, fx=1.5, fy=1.5, interpolation=cv2.INTER_CUBIC)
        return type(image)(gray=gray, scale=(1.0, 1.0), original_size=(gray.shape[1], gray.shape[0]))

    image0, image1 = default_pair()
    f0 = top_n(matcher.extractor.extract(load(image0)), args.keypoints)
    f1 = top_n(matcher.extractor.extract(load(image1)), args.keypoints)
    matcher.match_features(f0, f1)  # warm-up
    times = []
    for _ in range(3):
        result = matcher.match_features(f0, f1)
        times.append(result.timing["match_s"])
    blocks = [(it.keypoints0, it.keypoints1) for it in result.blocks]
    print(f"{args.mode} at {args.keypoints} keypoints, {args.threads} threads: "
          f"median {statistics.median(times):.3f} s of {', '.join(f'{t:.3f}' for t in times)}")
    print("keypoints per block:", ", ".join(f"{n0} x {n1}" for n0, n1 in blocks))
    with profile(record_shapes=True, with_flops=True) as prof:
        matcher.match_features(f0, f1)
    events = prof.key_averages()
    print(events.table(sort_by="self_cpu_time_total", row_limit=args.rows))
    flops = attention_flops(blocks, matcher.model.config.descriptor_dim)
    products_s, vectors_s = bmm_seconds(prof.key_averages(group_by_input_shape=True))
    print(f"attention products: {flops / 1e9:.1f} GFLOP in {products_s * 1e3:.0f} ms of aten::bmm "
          f"({flops / max(products_s, 1e-9) / 1e9:.0f} GFLOP/s); Sinkhorn's matrix-vector products "
          f"{vectors_s * 1e3:.0f} ms")
    counted = sum(event.flops for event in events if event.flops)
    print(f"all the products the profiler counts (attention, linear layers, assignment; not the in-place "
          f"addmm_): {counted / 1e9:.1f} GFLOP")
    return 0


def bmm_seconds(events) -> tuple[float, float]:
    """Self time of aten::bmm (events grouped by input shape): matrix by matrix (the attention
    products), and matrix by vector (Sinkhorn's, whose second factor is (B, n, 1))."""
    products = vectors = 0.0
    for event in events:
        if event.key != "aten::bmm":
            continue
        shapes = event.input_shapes
        by_vector = len(shapes) > 1 and len(shapes[1]) == 3 and shapes[1][-1] == 1
        if by_vector:
            vectors += event.self_cpu_time_total / 1e6
        else:
            products += event.self_cpu_time_total / 1e6
    return products, vectors


if __name__ == "__main__":
    raise SystemExit(main())
