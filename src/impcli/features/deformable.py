"""Deformable convolution (Dai et al. 2017) in plain torch, by bilinear gathering.

This is the operation of `torchvision.ops.deform_conv2d` without a mask (DCNv1), for stride 1
and dilation 1, which is all ALIKED uses: each output pixel samples its k x k input taps at
the regular grid position plus a learned, fractional (dy, dx) offset, and the samples are
weighted by the kernel as in an ordinary convolution. Out-of-image corners of a bilinear
sample count as zero, as in torchvision's kernel.
"""

from __future__ import annotations

import torch


def bilinear_corners(py: torch.Tensor, px: torch.Tensor, h: int, w: int
                     ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The four corners around fractional pixel positions (row `py`, column `px`) of an (h, w) map.

    Each corner is (row, column, weight): integer indices clamped into the map, and the bilinear
    weight, zero for a corner that lies outside, so that samples fade to zero within one pixel
    of the border and are zero beyond it (as grid_sample's zero padding).
    """
    y0, x0 = torch.floor(py), torch.floor(px)
    ly, lx = py - y0, px - x0
    corners = []
    for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
        for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
            inside = (yy >= 0) & (yy <= h - 1) & (xx >= 0) & (xx <= w - 1)
            corners.append((yy.clamp(0, h - 1).long(), xx.clamp(0, w - 1).long(), wy * wx * inside))
    return corners


def bilinear_gather(x: torch.Tensor, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
    """Sample (B, C, H, W) `x` at pixel positions (row `py`, column `px`), each (B, *S).

    Returns (B, *S, C). Pixel (i, j) is at row i, column j (no half-pixel shift); each of the
    four corners around a position that lies outside the image contributes zero, so a sample
    fades to zero within one pixel of the border and is zero beyond that.
    """
    b, c, h, w = x.shape
    shape = py.shape[1:]
    # (B * H * W, C): one row per pixel, so that a gather is a plain row lookup.
    rows = x.permute(0, 2, 3, 1).reshape(b * h * w, c)
    first = (torch.arange(b, device=x.device) * (h * w)).view(b, *([1] * len(shape)))
    out = x.new_zeros((b, *shape, c))
    for row, col, weight in bilinear_corners(py, px, h, w):
        index = first + row * w + col
        out.addcmul_(rows[index.reshape(-1)].view(b, *shape, c), weight.unsqueeze(-1))
    return out


def deform_conv2d(
    x: torch.Tensor,
    offset: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    padding: tuple[int, int] = (1, 1),
) -> torch.Tensor:
    """Deformable convolution, stride 1, dilation 1, one offset group, no mask.

    x: (B, C, H, W); weight: (O, C, kh, kw); offset: (B, 2 kh kw, H_out, W_out) laid out as
    torchvision's: channels 2k and 2k + 1 are the (dy, dx) of kernel tap k = i * kw + j.
    Returns (B, O, H_out, W_out).
    """
    b, c, h, w = x.shape
    o, c_w, kh, kw = weight.shape
    if c_w != c:
        raise ValueError(f"weight expects {c_w} input channels, x has {c}")
    taps = kh * kw
    if offset.shape[0] != b or offset.shape[1] != 2 * taps:
        raise ValueError(f"offset must be (B, {2 * taps}, H_out, W_out), not {tuple(offset.shape)}")
    ph, pw = padding
    h_out, w_out = offset.shape[-2:]
    if (h_out, w_out) != (h + 2 * ph - kh + 1, w + 2 * pw - kw + 1):
        raise ValueError(f"offset size {(h_out, w_out)} does not fit input {(h, w)} with padding {padding}")
    grid_i, grid_j = torch.meshgrid(
        torch.arange(kh, device=x.device, dtype=x.dtype), torch.arange(kw, device=x.device, dtype=x.dtype),
        indexing="ij",
    )
    rows = torch.arange(h_out, device=x.device, dtype=x.dtype) - ph
    cols = torch.arange(w_out, device=x.device, dtype=x.dtype) - pw
    # (B, H_out, W_out, taps, 2): the taps of a pixel side by side, so that the gathered samples
    # are already the rows of the matrix product below.
    offset = offset.view(b, taps, 2, h_out, w_out).permute(0, 3, 4, 1, 2)
    # Sample positions of every tap at every output pixel: (B, H_out, W_out, taps).
    py = rows.view(1, -1, 1, 1) + grid_i.reshape(1, 1, 1, taps) + offset[..., 0]
    px = cols.view(1, 1, -1, 1) + grid_j.reshape(1, 1, 1, taps) + offset[..., 1]
    samples = bilinear_gather(x, py, px)  # (B, H_out, W_out, taps, C)
    # The convolution proper: one matrix product over (tap, channel) per output pixel.
    columns = samples.reshape(b, h_out * w_out, taps * c)
    kernel = weight.permute(0, 2, 3, 1).reshape(o, taps * c)  # (O, tap, C) flattened like columns
    out = (columns @ kernel.t()).permute(0, 2, 1).reshape(b, o, h_out, w_out)
    if bias is not None:
        out = out + bias.view(1, o, 1, 1)
    return out
