"""The cluster options of `imp batch` and `imp reconstruct`: --scheduler, --workers, --shard-size.

Without them the commands run in this process, as before. With one of them the matching runs
on a Dask cluster through :class:`impcli.cluster.ClusterEngine`; this module only parses the
options, opens the client and prints where its dashboard is.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any, Callable, Iterator, TypeVar

import click

if TYPE_CHECKING:
    from ..cluster import ClusterEngine

F = TypeVar("F", bound=Callable[..., Any])

CLUSTER_KEYS = ("scheduler", "workers", "shard_size")


def cluster_options(func: F) -> F:
    """Add --scheduler, --workers and --shard-size (keyword arguments named as in CLUSTER_KEYS)."""
    func = click.option("--shard-size", type=click.IntRange(min=1), default=None, metavar="N",
                        help="Images or pairs per cluster task [default: from the cluster's threads, "
                             "at most 32 images or 64 pairs].")(func)
    func = click.option("--workers", type=click.IntRange(min=1), default=None, metavar="N",
                        help="Run on a local Dask cluster of N worker processes, one thread each.")(func)
    func = click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
                        help="Run on the workers of this Dask scheduler (needs impcli[cluster]; "
                             "the images, OUT and the weights on a shared file system).")(func)
    return func


def pop_cluster_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Take the cluster options out of a command's keyword arguments."""
    return {key: kwargs.pop(key, None) for key in CLUSTER_KEYS}


@contextlib.contextmanager
def cluster_engine(scheduler: str | None, workers: int | None, shard_size: int | None,
                   quiet: bool) -> Iterator["ClusterEngine | None"]:
    """The engine for the options, with its client open; None when no cluster was asked for."""
    from ..errors import ImpError
    from .common import stderr_console

    if scheduler and workers:
        raise ImpError("give --scheduler or --workers, not both")
    if not scheduler and not workers:
        if shard_size is not None:
            raise ImpError("--shard-size needs --scheduler or --workers")
        yield None
        return
    from ..cluster import ClusterEngine, cluster_client, dashboard_link
    from ..cluster.connect import worker_summary

    with cluster_client(scheduler, workers) as client:
        count, threads, gpus = worker_summary(client)
        link = dashboard_link(client) or "none (install bokeh for Dask's dashboard)"
        where = scheduler or "a local cluster"
        stderr_console(quiet).print(f"dask: {where}, {count} workers ({threads} threads"
                                    f"{', one GPU each' if gpus else ''}); dashboard: {link}", soft_wrap=True)
        yield ClusterEngine(client, shard_size=shard_size)
