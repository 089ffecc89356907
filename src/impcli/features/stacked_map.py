"""ALIKED's dense descriptor map, read only at the pixels its descriptor head reads.

ALIKED stacks four encoder levels, upsampled to full resolution, into one (C, H, W) map and
normalises each pixel's vector to unit length; SDDH then reads it at N x (K^2 + 4M) pixels
(a K x K patch and the four corners of M bilinear samples per keypoint). Formed densely, that
map is 128 x 704 x 1024 floats (368 MB) for a 1024 x 683 image, and stacking, squaring and
dividing it took about a third of an extraction on a 2-core CPU. `StackedMap` keeps the levels
at their own resolutions and computes a pixel's unit vector only when asked: the upsampling is
bilinear with aligned corners, so a pixel of an upsampled level is a bilinear sample of the
level itself (`grid_sample` with `align_corners=True` at the same source position). The values
are the dense map's, up to float rounding (`dense` forms it, for tests and for checking).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class StackedMap:
    """The unit-normalised stack of `levels`, each upsampled to `padded` size, cropped.

    `levels[0]` is at full (padded) resolution and the others are coarser; each is (C_k, H_k, W_k)
    with `padded` an exact multiple of (H_k, W_k). Map pixel (x, y) is padded pixel
    (x + left, y + top), for x < width and y < height.
    """

    levels: tuple[torch.Tensor, ...]
    padded: tuple[int, int]
    origin: tuple[int, int]
    size: tuple[int, int]

    @property
    def channels(self) -> int:
        return sum(level.shape[0] for level in self.levels)

    def at_pixels(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(P, C) unit vectors at integer map pixels (x, y), each (P,) and inside the map."""
        top, left = self.origin
        rows, cols = y + top, x + left
        full = self.levels[0]
        parts = [full[:, rows, cols]]
        coarse = self.levels[1:]
        if coarse:
            height, width = self.padded
            # The source position of output pixel o in an aligned-corners upsampling is
            # o (in - 1) / (out - 1): in grid_sample's aligned coordinates, 2 o / (out - 1) - 1.
            grid = torch.stack([2.0 * cols / (width - 1) - 1, 2.0 * rows / (height - 1) - 1], dim=-1)
            grid = grid.to(full.dtype).view(1, 1, -1, 2)
            for level in coarse:
                sampled = F.grid_sample(level[None], grid, mode="bilinear", align_corners=True)
                parts.append(sampled[0, :, 0])
        return F.normalize(torch.cat(parts, dim=0).t(), p=2.0, dim=1)

    def bilinear(self, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        """(P, C) bilinear samples at fractional map pixels (px, py), each (P,).

        As `F.grid_sample(dense, ..., align_corners=True)` with zero padding: each of the four
        corners around a position that lies outside the map contributes zero.
        """
        height, width = self.size
        x0, y0 = torch.floor(px), torch.floor(py)
        lx, ly = px - x0, py - y0
        xs, ys, weights = [], [], []
        for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
            for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
                inside = (xx >= 0) & (xx <= width - 1) & (yy >= 0) & (yy <= height - 1)
                xs.append(xx.clamp(0, width - 1).long())
                ys.append(yy.clamp(0, height - 1).long())
                weights.append(wx * wy * inside)
        corners = self.at_pixels(torch.cat(xs), torch.cat(ys)).view(4, len(px), -1)
        return (corners * torch.stack(weights)[..., None]).sum(dim=0)

    def dense(self) -> torch.Tensor:
        """The (C, height, width) map itself, formed as ALIKED's reference forms it."""
        height, width = self.padded
        upsampled = [self.levels[0]] + [
            F.interpolate(level[None], size=(height, width), mode="bilinear", align_corners=True)[0]
            for level in self.levels[1:]
        ]
        top, left = self.origin
        h, w = self.size
        stacked = torch.cat(upsampled, dim=0)[:, top : top + h, left : left + w]
        return F.normalize(stacked, p=2.0, dim=0)
