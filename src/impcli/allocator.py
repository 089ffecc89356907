"""How the C allocator and the kernel treat large blocks of memory.

`keep_freed_memory` is one process-wide setting, made by the CLI; `advise_huge_pages` is
advice for one buffer, which the matcher's scratch memory takes. No heavy imports here: the
CLI applies the first before any command's own imports.
"""

from __future__ import annotations

import ctypes
import os
import platform
from collections.abc import MutableMapping

#: glibc's mallopt parameters (malloc.h), and what `keep_freed_memory` sets them to.
M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
TRIM_THRESHOLD = 2**31 - 1
#: The same settings as environment variables, which processes started later read at start-up.
MALLOC_VARIABLES = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD), "MALLOC_ARENA_MAX": "1"}


def keep_freed_memory(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Have glibc's malloc keep freed memory for reuse, in this process and in its children.

    By default glibc maps every block above 32 MB afresh and unmaps it when it is freed, so each
    large tensor starts on new pages that the kernel faults in on first touch. An ALIKED
    extraction allocates maps of 46-92 MB one after another; on this project's 2-core virtual
    machine those faults took about a third of its time (docs/performance.md). With mapping off and a
    2 GB trim threshold, freed blocks stay in the heap and are reused; the price is that the
    process keeps about its peak memory until it ends. One arena for all threads, so that what
    the extraction threads free is reused by the matcher in the main thread: with an arena per
    thread, `imp match`'s first block took 0.34-0.36 s after both images were extracted side by
    side against 0.25-0.27 s with one arena, the difference being first touches of the main
    thread's own heap. The CLI calls this once per command.

    Does nothing and returns False off glibc, or where the user has tuned malloc already (a
    MALLOC_ variable of `MALLOC_VARIABLES` or GLIBC_TUNABLES set): the user has chosen.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    if "GLIBC_TUNABLES" in environ or any(name in environ for name in MALLOC_VARIABLES):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    if not (mallopt(M_MMAP_MAX, 0) and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) and mallopt(M_ARENA_MAX, 1)):
        return False
    # Worker processes (imp batch --workers, data builders) read these when they start.
    environ.update(MALLOC_VARIABLES)
    return True


#: madvise(2) advice (linux/mman.h): back this range with transparent huge pages.
MADV_HUGEPAGE = 14
#: A transparent huge page on x86-64 (and on arm64 with 4 KB base pages).
HUGE_PAGE = 2 * 2**20


def advise_huge_pages(address: int, length: int) -> bool:
    """Ask Linux to back the 2 MB-aligned part of [address, address + length) with huge pages.

    Meant for a large buffer that is about to be written for the first time. A fresh 64 MB
    buffer is 16,384 small pages, each faulted in on first touch; on this project's virtual
    machines a 2048 x 2048 q k^T into such a buffer took 31 ms, against 13 ms with this advice
    and 9 ms into memory already touched (`tools/time_products.py`; docs/performance.md). With the
    advice it is 32 huge-page faults. It changes no value and holds no memory
    after the buffer is freed (unlike `keep_freed_memory`), so a library may give it.

    Where transparent huge pages are "always", memory is backed so already; where they are
    "never", the advice is ignored. Returns False (and does nothing) off Linux, for a range
    with no whole huge page in it, or when the call fails.
    """
    start = -(-address // HUGE_PAGE) * HUGE_PAGE
    end = (address + length) // HUGE_PAGE * HUGE_PAGE
    if end <= start or platform.system() != "Linux":
        return False
    try:
        madvise = ctypes.CDLL(None).madvise
    except (OSError, AttributeError):
        return False
    madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    madvise.restype = ctypes.c_int
    return madvise(start, end - start, MADV_HUGEPAGE) == 0
