"""Memory for the large matrices of one matching call, reused by every block.

A fresh N x M matrix is memory the operating system maps page by page on first touch. On this
project's 2-core machine a new 64 MB tensor took four to six times as long to fill as a reused
one, longer than the softmax over it; at 2k keypoints each block makes four attention matrices
(64 MB each) and the assignment makes three of 16-32 MB. A `Workspace` holds one buffer per
named slot, sized by its first, largest request: EIMP's pooling only ever shrinks the sets
after that, so later blocks get views of the same memory.

Each new buffer on the CPU is advised to huge pages before its first touch
(`impcli.allocator.advise_huge_pages`): without that, the page faults of a fresh 64 MB
matrix cost about as much again as the product that first writes it, on every call, unless
the process keeps freed memory (the CLI does; a library user's process need not).

The caller makes one per call (`pipeline.iterative.run_loop` does) and drops it after: the
network itself keeps nothing between calls. A tensor taken from a slot is valid until the
slot is taken again.
"""

from __future__ import annotations

import math

import torch

from ..allocator import advise_huge_pages


class Workspace:
    """Named, reusable buffers: `take(slot, shape, dtype, device)`."""

    def __init__(self) -> None:
        self._slots: dict[str, torch.Tensor] = {}

    def take(self, slot: str, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """An uninitialised contiguous tensor of `shape` and `dtype` in slot `slot`'s memory,
        which grows (once, by a new allocation) when the request is larger than any before."""
        nbytes = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        buffer = self._slots.get(slot)
        if buffer is None or buffer.numel() < nbytes or buffer.device != torch.device(device):
            # Bytes, so that one slot serves any dtype (views start at the allocation, which is aligned).
            buffer = self._slots[slot] = torch.empty(nbytes, dtype=torch.uint8, device=device)
            if buffer.device.type == "cpu":
                advise_huge_pages(buffer.data_ptr(), nbytes)
        return buffer[:nbytes].view(dtype).view(shape)

    def nbytes(self) -> int:
        """Memory held, all slots together."""
        return sum(b.numel() for b in self._slots.values())
