"""How the C allocator treats freed memory: one process-wide setting, made by the CLI.

No heavy imports here: the CLI applies it before any command's own imports.
"""

from __future__ import annotations

import ctypes
import os
import platform
from collections.abc import MutableMapping

#: glibc's mallopt parameters (malloc.h), and what `keep_freed_memory` sets them to.
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
TRIM_THRESHOLD = 2**31 - 1
#: The same settings as environment variables, which processes started later read at start-up.
MALLOC_VARIABLES = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD)}


def keep_freed_memory(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Have glibc's malloc keep freed memory for reuse, in this process and in its children.

    By default glibc maps every block above 32 MB afresh and unmaps it when it is freed, so each
    large tensor starts on new pages that the kernel faults in on first touch. An ALIKED
    extraction allocates maps of 46-92 MB one after another; on this project's 2-core virtual
    machine those faults took about a third of its time (README, Speed). With mapping off and a
    2 GB trim threshold, freed blocks stay in the heap and are reused; the price is that the
    process keeps about its peak memory until it ends. The CLI calls this once per command.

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
    if not (mallopt(M_MMAP_MAX, 0) and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)):
        return False
    # Worker processes (imp batch --workers, data builders) read these when they start.
    environ.update(MALLOC_VARIABLES)
    return True
