"""ALIKED's dense descriptor map, read only at the pixels its descriptor head reads.

ALIKED stacks four encoder levels, upsampled to full resolution, into one (C, H, W) map and
normalises each pixel's vector to unit length; SDDH then reads it at N x (K^2 + 4M) pixels
(a K x K patch and the four corners of M bilinear samples per keypoint). Formed densely, that
map is 128 x 704 x 1024 floats (368 MB) for a 1024 x 683 image, and stacking, squaring and
dividing it took about a third of an extraction on a 2-core CPU. `StackedMap` keeps the levels
at their own resolutions and computes a pixel's unit vector only when asked: the upsampling is
bilinear with aligned corners, so a pixel of an upsampled level is a bilinear sample of the
level itself at the same source position. The levels are stored channels-last, so that each
sample gathers whole rows. The values are the dense map's, up to float rounding (`dense` forms
it, for tests and for checking).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .deformable import bilinear_corners


@dataclass(frozen=True)
class StackedMap:
    """The unit-normalised stack of `levels`, each upsampled to `padded` size, cropped.

    Each level is channels-last, (H_k, W_k, C_k), so that a pixel's channels are one row to
    gather; `levels[0]` is at full (padded) resolution and the others are coarser, with `padded`
    an exact multiple of each (H_k, W_k). Map pixel (x, y) is padded pixel (x + left, y + top),
    for x < width and y < height.
    """

    levels: tuple[torch.Tensor, ...]
    padded: tuple[int, int]
    origin: tuple[int, int]
    size: tuple[int, int]

    @property
    def channels(self) -> int:
        return sum(level.shape[-1] for level in self.levels)

    def at_pixels(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(P, C) unit vectors at integer map pixels (x, y), each (P,) and inside the map."""
        stacked = self._stacked(x, y)
        return stacked.div_(unit_lengths(stacked))

    def bilinear(self, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        """(P, C) bilinear samples at fractional map pixels (px, py), each (P,).

        As `F.grid_sample(dense, ..., align_corners=True)` with zero padding: each of the four
        corners around a position that lies outside the map contributes zero.
        """
        ys, xs, weights = zip(*bilinear_corners(py, px, *self.size))
        n = len(px)
        corners = self._stacked(torch.cat(xs), torch.cat(ys))
        # Each corner's unit length folds into its weight: the corners are never divided.
        scaled = torch.cat(weights)[:, None] / unit_lengths(corners)
        samples = corners[:n] * scaled[:n]
        for i in range(1, 4):
            samples.addcmul_(corners[i * n : (i + 1) * n], scaled[i * n : (i + 1) * n])
        return samples

    def _stacked(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(P, C) vectors of the stack before normalising, at integer map pixels (x, y)."""
        top, left = self.origin
        rows, cols = y + top, x + left
        height, width = self.padded
        full = self.levels[0]
        stacked = full.new_empty((len(x), self.channels))
        start = full.shape[-1]
        torch.index_select(full.view(height * width, start), 0, rows * width + cols, out=stacked[:, :start])
        for level in self.levels[1:]:
            h, w, c = level.shape
            # Output pixel o of an aligned-corners upsampling reads source position o (in - 1) / (out - 1).
            sx, sy = cols * ((w - 1) / (width - 1)), rows * ((h - 1) / (height - 1))
            level_bilinear(level, sx, sy, out=stacked[:, start : start + c])
            start += c
        return stacked

    def dense(self) -> torch.Tensor:
        """The (C, height, width) map itself, formed as ALIKED's reference forms it."""
        height, width = self.padded
        upsampled = [self.levels[0].permute(2, 0, 1)] + [
            F.interpolate(level.permute(2, 0, 1)[None], size=(height, width), mode="bilinear", align_corners=True)[0]
            for level in self.levels[1:]
        ]
        top, left = self.origin
        h, w = self.size
        stacked = torch.cat(upsampled, dim=0)[:, top : top + h, left : left + w]
        return F.normalize(stacked, p=2.0, dim=0)


def unit_lengths(vectors: torch.Tensor) -> torch.Tensor:
    """(P, 1) lengths of (P, C) vectors, at least 1e-12 (as `F.normalize` divides)."""
    return torch.linalg.vector_norm(vectors, dim=1, keepdim=True).clamp_min_(1e-12)


def level_bilinear(level: torch.Tensor, sx: torch.Tensor, sy: torch.Tensor, out: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """(P, C) bilinear samples of a channels-last (H, W, C) level at positions inside it (into `out`)."""
    h, w, c = level.shape
    rows = level.view(h * w, c)
    x0 = sx.floor().clamp_(0, w - 1)
    y0 = sy.floor().clamp_(0, h - 1)
    lx, ly = (sx - x0)[:, None], (sy - y0)[:, None]
    left, top = x0.long(), y0.long() * w
    right = (left + 1).clamp_(max=w - 1)
    bottom = (y0.long() + 1).clamp_(max=h - 1) * w
    upper = torch.lerp(rows[top + left], rows[top + right], lx)
    lower = torch.lerp(rows[bottom + left], rows[bottom + right], lx)
    return torch.lerp(upper, lower, ly, out=out)
