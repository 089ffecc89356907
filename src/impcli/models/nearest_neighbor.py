"""Descriptor-only baselines: mutual nearest neighbour, and nearest neighbour + Lowe's ratio test.

Both compare descriptors by Euclidean distance. The distance matrix is never held whole:
rows of image 0 are processed in chunks, keeping for each row its two nearest neighbours in
image 1 and, across chunks, each column's nearest row in image 0. So 8k x 8k descriptors
need a few tens of MB, not 256 MB.

Inputs are numpy arrays or torch tensors (N, D); outputs are numpy: matches (M, 2) int64
indices into desc0 / desc1, and scores (M,) float32, higher is better.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

import numpy as np
import torch

from ..errors import ImpError

DescriptorArray = Union[np.ndarray, torch.Tensor]

#: Elements of one block of the distance matrix (32 MB in float32).
CHUNK_ELEMENTS = 1 << 23


@dataclass
class Neighbours:
    """Nearest-neighbour structure of two descriptor sets (squared L2 distances).

    nn01[i]: nearest j for row i; dist1[i], dist2[i]: squared distances to the nearest and
    second-nearest j (inf when image 1 has a single descriptor); nn10[j]: nearest i for j.
    """

    nn01: torch.Tensor
    dist1: torch.Tensor
    dist2: torch.Tensor
    nn10: torch.Tensor


def _as_tensor(desc: DescriptorArray, device: torch.device | str | None) -> torch.Tensor:
    t = desc if isinstance(desc, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(desc))
    if t.ndim != 2:
        raise ImpError(f"descriptors must be an (N, D) array, got shape {tuple(t.shape)}")
    return t.to(device=device if device is not None else t.device, dtype=torch.float32)


def _check_pair(desc0: torch.Tensor, desc1: torch.Tensor) -> None:
    if desc0.shape[1] != desc1.shape[1]:
        raise ImpError(f"descriptor sizes differ: {desc0.shape[1]} and {desc1.shape[1]}")


def nearest_neighbours(
    desc0: DescriptorArray,
    desc1: DescriptorArray,
    device: torch.device | str | None = None,
    chunk_elements: int = CHUNK_ELEMENTS,
) -> Neighbours:
    """Two nearest neighbours of every desc0 row in desc1, and the nearest desc0 row of every desc1 row."""
    d0, d1 = _as_tensor(desc0, device), _as_tensor(desc1, device)
    d1 = d1.to(d0.device)
    _check_pair(d0, d1)
    n0, n1 = len(d0), len(d1)
    sq0, sq1 = d0.square().sum(1), d1.square().sum(1)

    nn01 = torch.zeros(n0, dtype=torch.long, device=d0.device)
    dist1 = torch.full((n0,), float("inf"), device=d0.device)
    dist2 = torch.full((n0,), float("inf"), device=d0.device)
    col_best = torch.full((n1,), float("inf"), device=d0.device)
    nn10 = torch.zeros(n1, dtype=torch.long, device=d0.device)
    rows = max(1, chunk_elements // max(1, n1))
    for start in range(0, n0 if n1 else 0, rows):
        stop = min(start + rows, n0)
        # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b; rounding can make it slightly negative.
        dist = (sq0[start:stop, None] + sq1[None, :] - 2.0 * d0[start:stop] @ d1.T).clamp_min_(0.0)
        k = min(2, n1)
        best = dist.topk(k, dim=1, largest=False)
        nn01[start:stop] = best.indices[:, 0]
        dist1[start:stop] = best.values[:, 0]
        if k == 2:
            dist2[start:stop] = best.values[:, 1]
        # Strict '<' keeps the earliest row on ties, as a single argmin over all rows would.
        chunk_best = dist.min(dim=0)
        better = chunk_best.values < col_best
        col_best = torch.where(better, chunk_best.values, col_best)
        nn10 = torch.where(better, chunk_best.indices + start, nn10)
    return Neighbours(nn01, dist1, dist2, nn10)


def _mutual(nb: Neighbours) -> torch.Tensor:
    """Mask of desc0 rows whose nearest neighbour has them as its nearest neighbour."""
    rows = torch.arange(len(nb.nn01), device=nb.nn01.device)
    if len(nb.nn10) == 0:
        return torch.zeros_like(rows, dtype=torch.bool)
    return nb.nn10[nb.nn01] == rows


def _pack(keep: torch.Tensor, nb: Neighbours, scores: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    idx0 = torch.nonzero(keep).squeeze(1)
    matches = torch.stack([idx0, nb.nn01[idx0]], 1)
    return (
        matches.cpu().numpy().astype(np.int64).reshape(-1, 2),
        scores[idx0].cpu().numpy().astype(np.float32),
    )


def mutual_nn(
    desc0: DescriptorArray, desc1: DescriptorArray, device: torch.device | str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) that are each other's nearest neighbour.

    Scores are ``1 - d^2 / 2`` for the squared distance d^2: the dot product for unit-norm
    descriptors (RootSIFT, SuperPoint), so 1 is a perfect match.
    """
    nb = nearest_neighbours(desc0, desc1, device)
    return _pack(_mutual(nb), nb, 1.0 - 0.5 * nb.dist1)


def nn_ratio(
    desc0: DescriptorArray,
    desc1: DescriptorArray,
    ratio: float = 0.8,
    mutual: bool = False,
    device: torch.device | str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours passing Lowe's ratio test, distance(1st) < ratio * distance(2nd).

    A tie between the two nearest neighbours (ratio 1) is ambiguous and never passes.
    ``mutual=True`` also requires the match to be mutual. Scores are ``1 - d1 / d2``, how
    clearly the match beats the runner-up (1 with no runner-up at all).
    """
    if not 0.0 < ratio <= 1.0:
        raise ImpError(f"the ratio of the ratio test must be in (0, 1], got {ratio}")
    nb = nearest_neighbours(desc0, desc1, device)
    # Compare squared distances: d1 < r * d2  <=>  d1^2 < r^2 * d2^2 (both non-negative).
    keep = nb.dist1 < (ratio * ratio) * nb.dist2
    if mutual:
        keep &= _mutual(nb)
    distance_ratio = torch.where(
        torch.isinf(nb.dist2), torch.zeros_like(nb.dist1), (nb.dist1 / nb.dist2.clamp_min(1e-30)).sqrt()
    )
    return _pack(keep, nb, 1.0 - distance_ratio)
