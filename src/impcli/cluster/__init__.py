"""The batch engine on a Dask cluster: many machines (or processes) matching one pairs list.

    from impcli.cluster import ClusterEngine, cluster_client

    with cluster_client("tcp://scheduler:8786") as client:      # or cluster_client(workers=4)
        counts = ClusterEngine(client).run_batch("pairs.txt", "scene/", "out/", {"mode": "eimp"})

The files are those of :mod:`impcli.batch` (features.h5, matches.h5 in hloc's layout,
failures.txt), with the same content as a one-process run of the same pairs. Modules:
`connect` (the Dask client, a local cluster; the only import of Dask), `engine` (the client
side: shards planned, submitted, followed and merged), `tasks` (the worker side: one task per
shard, the matcher loaded once per worker), `shards` (the shard files, written atomically).

Needs `pip install 'impcli[cluster]'`; importing this package does not import Dask.
"""

from __future__ import annotations

from .connect import cluster_client, dashboard_link, require_distributed
from .engine import ClusterEngine

__all__ = ["ClusterEngine", "cluster_client", "dashboard_link", "require_distributed"]
