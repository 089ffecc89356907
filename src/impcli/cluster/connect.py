"""Reaching a Dask cluster: a running scheduler, or a local cluster of worker processes.

Dask (`pip install 'impcli[cluster]'`) is imported only here and only when asked for, so the
rest of impcli, and `imp batch` without a cluster, never need it.
"""

from __future__ import annotations

import contextlib
import logging
from typing import TYPE_CHECKING, Any, Iterator

from ..errors import ImpError

if TYPE_CHECKING:
    from distributed import Client

INSTALL_HINT = "pip install 'impcli[cluster]' (dask[distributed])"

#: Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand freed memory back
#: sooner). That also fixes glibc's mmap threshold, so every large torch temporary becomes a fresh
#: mmap and its page faults: a 1024-keypoint match ran 19-55 % slower (docs/cluster.md).
#: Local workers get glibc's defaults instead, as a one-process `imp batch` has; None unsets it.
TRIM_SETTING = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"

#: The Dask resource a GPU worker declares (`dask worker ... --resources GPU=1`); each task
#: then holds one, so a GPU never runs two matchers at once.
GPU_RESOURCE = "GPU"


def require_distributed() -> Any:
    """The `distributed` module, or an ImpError saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise ImpError(f"running on a cluster needs Dask's distributed scheduler: {INSTALL_HINT}") from None
    return distributed


@contextlib.contextmanager
def cluster_client(scheduler: str | None = None, workers: int | None = None, *, threads_per_worker: int = 1,
                   timeout_s: float = 30.0, dashboard_address: str = ":8787") -> Iterator["Client"]:
    """A Dask client: connected to `scheduler` (tcp://HOST:8786), or to a local cluster of
    `workers` processes with `threads_per_worker` threads each, closed on exit.

    An unreachable scheduler is an ImpError after `timeout_s` seconds.
    """
    if (scheduler is None) == (workers is None):
        raise ImpError("give either a scheduler address or a number of local workers")
    if workers is not None and workers < 1:
        raise ImpError(f"the number of workers must be at least 1, not {workers}")
    distributed = require_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ImpError(f"cannot reach the Dask scheduler at {scheduler}: {first}") from None
        with client:
            yield client
        return
    import dask

    # Processes, not threads: torch and OpenCV each hold a process-wide thread pool, and a
    # killed or crashed worker must not take the client with it.
    with dask.config.set({TRIM_SETTING: None}):
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=threads_per_worker, processes=True,
                                           dashboard_address=dashboard_address, silence_logs=logging.ERROR)
    with cluster, distributed.Client(cluster) as client:
        yield client


def dashboard_link(client: "Client") -> str | None:
    """The address of the cluster's dashboard, or None when it has none (bokeh missing)."""
    info = client.scheduler_info()
    if "dashboard" not in info.get("services", {}):
        return None
    return str(client.dashboard_link)


def worker_summary(client: "Client") -> tuple[int, int, bool]:
    """(workers, threads in all, whether every worker declares a GPU resource)."""
    workers = list(client.scheduler_info()["workers"].values())
    threads = sum(int(w.get("nthreads", 1)) for w in workers)
    gpus = bool(workers) and all(w.get("resources", {}).get(GPU_RESOURCE, 0) >= 1 for w in workers)
    return len(workers), threads, gpus
