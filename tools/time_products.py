"""The matrix products the matcher forms, timed with rows of aligned and unaligned length.

    python tools/time_products.py [--threads 2] [--runs 9]

Prints, for key counts that are and are not multiples of 8, the time of q k^T into a
contiguous (4 heads, N, M) matrix, and of one attention matrix as EIMP's fast path forms it
(product, softmax, key scores and two messages) with its rows padded by `models.imp.aligned`
and without (the same values either way); then a 2048 x 2048 q k^T into a fresh buffer, as a
matching call's first block writes one, with the buffer advised to huge pages
(`allocator.advise_huge_pages`, as the workspace does) and without. Medians of interleaved
runs; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable


def median_ms(functions: dict[str, Callable[[], object]], runs: int) -> dict[str, float]:
    """Median wall time of each function in milliseconds, the functions interleaved run by run."""
    for function in functions.values():
        function()
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(runs):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: statistics.median(values) for name, values in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=9)
    args = parser.parse_args(argv)

    import torch

    from impcli.allocator import advise_huge_pages
    from impcli.models import imp
    from impcli.models.imp import received_attention

    torch.set_num_threads(args.threads)  # glibc's malloc as it is: the last timing needs fresh pages
    heads, width = 4, 32
    attention = imp.IMP(imp.IMPConfig()).blocks[0].self_attention.attention
    print(f"{'queries x keys':>15}  {'q k^T':>9}  {'GFLOP/s':>7}  {'one matrix, padded rows':>23}  {'unpadded':>9}")
    for queries, keys in ((1694, 1694), (1712, 1712), (1694, 1602), (1370, 1207), (2048, 2048)):
        q = torch.randn(1, queries, heads, width).transpose(1, 2)
        k, v, v2 = (torch.randn(1, keys, heads, width).transpose(1, 2) for _ in range(3))
        logits = torch.empty(1, heads, queries, keys)

        def chain(align: Callable[[int], int]) -> Callable[[], object]:
            out = torch.empty(1, heads, queries, align(keys))  # reused, as the workspace's slot is

            def run() -> object:
                imp.aligned, saved = align, imp.aligned
                try:
                    prob = attention.probabilities(q, k, out=out)
                finally:
                    imp.aligned = saved
                return received_attention(prob, fast=True), prob @ v, prob @ v2
            return run

        with torch.no_grad():
            ms = median_ms({"product": lambda: torch.matmul(q, k.transpose(-1, -2), out=logits),
                            "padded": chain(imp.aligned), "unpadded": chain(lambda columns: columns)}, args.runs)
        rate = 2 * heads * queries * keys * width / ms["product"] / 1e6
        print(f"{queries:>7} x {keys:<5}  {ms['product']:7.2f} ms  {rate:7.0f}  {ms['padded']:20.2f} ms  "
              f"{ms['unpadded']:6.2f} ms")

    q, k = torch.randn(1, heads, 2048, width), torch.randn(1, heads, 2048, width)

    def into_fresh_memory(advise: bool) -> Callable[[], object]:
        def run() -> float:
            buffer = torch.empty(heads * 2048 * 2048 * 4, dtype=torch.uint8)  # above glibc's mmap threshold
            if advise:
                advise_huge_pages(buffer.data_ptr(), buffer.numel())
            out = buffer.view(torch.float32).view(1, heads, 2048, 2048)
            return float(torch.matmul(q, k.transpose(-1, -2), out=out)[0, 0, 0, 0])
        return run

    ms = median_ms({"advised": into_fresh_memory(True), "plain": into_fresh_memory(False)}, args.runs)
    print(f"2048 x 2048 q k^T into fresh memory: {ms['advised']:.2f} ms advised to huge pages, "
          f"{ms['plain']:.2f} ms not")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
