"""Choosing the torch device, the CPU threads and the precision: one rule for matching, training
and benchmarks."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

from .errors import ImpError, ImpWarning

#: Environment variables through which a user has already chosen the thread count.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def resolve_device(name: str) -> torch.device:
    """'auto' picks CUDA when it is there, else the CPU; an unavailable or unknown device is an ImpError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ImpError(f"device {name!r} asked for, but CUDA is not available (try --device cpu)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ImpError(f"unknown device {name!r}; use cpu, cuda or auto") from None


# --- threads ------------------------------------------------------------------------------------


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask: a container's or taskset's limit)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def busy_cpus(loadavg: str | None = None) -> int:
    """CPUs other processes keep busy: the 1-minute load average, rounded, but never more than
    the tasks running right now besides this one (0 where unknown).

    The load average lags by about a minute: right after a long job ends it still reads ~2 on a
    2-core machine, and the next command would run on one thread with both cores idle (seen
    here in a sequence of benchmarks). The running count of /proc/loadavg (its fourth field,
    "running/total", this process included) says whether that load is still there.
    loadavg: the text of /proc/loadavg (read from the file when None).
    """
    try:
        text = loadavg if loadavg is not None else Path("/proc/loadavg").read_text()
        fields = text.split()
        average = int(float(fields[0]) + 0.5)
        running = int(fields[3].split("/")[0])
        return max(0, min(average, running - 1))
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.getloadavg()[0] + 0.5)
    except (AttributeError, OSError):
        return 0


#: torch's own thread count when this module was imported (the physical cores, or what the
#: user set), before any default of ours replaced it.
_TORCH_THREADS = torch.get_num_threads()
#: The default, worked out once per process (see `default_threads`).
_chosen: list[int] = []


def default_threads(cpus: int | None = None, busy: int | None = None, torch_default: int | None = None) -> int | None:
    """The thread count a matcher uses when none is given, or None to leave torch's alone.

    min(usable CPUs, torch's own default (the physical cores)) less the CPUs other processes
    keep busy, at least 1. torch's OpenMP threads wait for each other at every operation: one
    of them descheduled by another process stalls the rest, and on this project's 2-core machine
    with other jobs running, 2 threads ran the matcher up to 2.5x slower than 1 (docs/performance.md).
    None when OMP_NUM_THREADS or MKL_NUM_THREADS is set: the user has chosen.

    Without arguments the answer is worked out at the first call and kept for the process: a
    later matcher in the same run (imp eval builds one per method) would otherwise count this
    process's own work as other processes' load.
    """
    if any(os.environ.get(name) for name in THREAD_VARIABLES):
        return None
    measured = cpus is None and busy is None and torch_default is None
    if measured and _chosen:
        return _chosen[0]
    cpus = usable_cpus() if cpus is None else cpus
    busy = busy_cpus() if busy is None else busy
    torch_default = _TORCH_THREADS if torch_default is None else torch_default
    threads = max(1, min(cpus, torch_default) - busy)
    if measured:
        _chosen.append(threads)
    return threads


def clamp_threads(threads: int, cpus: int | None = None) -> int:
    """`threads`, or the CPUs this process may use where it asks for more, with an ImpWarning.

    More threads than CPUs only wait for one another: `--threads 999` on 2 cores took 17.0 s
    for the example pair against 1.5 s with the default.
    """
    cpus = usable_cpus() if cpus is None else cpus
    if threads > cpus:
        warnings.warn(ImpWarning(f"--threads {threads} is more than the {cpus} CPUs this process may use; "
                                 f"using {cpus}"), stacklevel=2)
        return cpus
    return threads


def set_threads(threads: int | None) -> int:
    """Give torch and OpenCV `threads` (None: `default_threads`; at most the usable CPUs, see
    `clamp_threads`); the count torch now uses."""
    chosen = clamp_threads(int(threads)) if threads else default_threads()
    if chosen:
        import cv2

        torch.set_num_threads(int(chosen))
        cv2.setNumThreads(int(chosen))
    return torch.get_num_threads()


# --- precision ----------------------------------------------------------------------------------


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_has_fast_bf16() -> bool:
    """Does this CPU compute bfloat16 natively (AMX tiles, or AVX-512 BF16)?

    Without either, bf16 matrix products are emulated and slower than float32.
    """
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if all(callable(probe) for probe in probes):
        return any(probe() for probe in probes if callable(probe))
    return bool(_cpu_flags() & {"amx_bf16", "avx512_bf16"})


def resolve_precision(name: str | None, device: torch.device) -> torch.dtype:
    """The dtype the network blocks run in: fp32 (also None, the default), bf16, or auto: bf16
    only on a CPU that computes it natively, else fp32. CUDA stays fp32 under auto: the bf16
    path is untested on a GPU.

    auto is not the default: a path is the default only if every development set stays within
    0.5 AUC@10 of float32, and bf16 moved three of them by 2-3 points (docs/performance.md).
    """
    if name == "auto":
        return torch.bfloat16 if device.type == "cpu" and cpu_has_fast_bf16() else torch.float32
    if name in (None, "fp32"):
        return torch.float32
    if name == "bf16":
        return torch.bfloat16
    raise ImpError(f"unknown precision {name!r}; use fp32, bf16 or auto")


def precision_name(dtype: torch.dtype) -> str:
    return {torch.float32: "fp32", torch.bfloat16: "bf16"}[dtype]
