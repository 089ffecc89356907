"""SuperPoint (DeTone, Malisiewicz, Rabinovich 2018): a CNN keypoint detector and descriptor.

The network is the standard one, with the parameter names of MagicLeap's SuperPointNet (as in
SuperGlue's `superpoint.py`), so the widely used `superpoint_v1.pth` loads unchanged. Those
weights are under a non-commercial licence and are not shipped; `find_superpoint_weights`
says where the file is looked for.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ImpError
from ..io.images import LoadedImage
from ..safe_torch import load_tensors
from ..weights import resolve_weights
from .base import Features, check_max_keypoints, rank_keypoints

SUPERPOINT_FILENAME = "superpoint_v1.pth"
SUPERPOINT_ENV_VAR = "IMPCLI_SUPERPOINT_WEIGHTS"

#: The network works on 8x8 cells: three 2x2 poolings.
CELL = 8


def find_superpoint_weights(explicit: str | os.PathLike[str] | None = None) -> Path:
    """Path of `superpoint_v1.pth`: `explicit`, then $IMPCLI_SUPERPOINT_WEIGHTS, then `weights/`,
    then the user cache. Raises ImpError naming every place looked."""
    return resolve_weights(
        SUPERPOINT_FILENAME,
        explicit=explicit,
        env_var=SUPERPOINT_ENV_VAR,
        hint=(
            "The file is not shipped with impcli (MagicLeap's SuperPoint weights are under a "
            "non-commercial licence): get superpoint_v1.pth yourself and put it in one of those "
            f"places, set ${SUPERPOINT_ENV_VAR}, or pass its path."
        ),
    )


class SuperPointNet(nn.Module):
    """Shared VGG-style encoder, a 65-channel detector head and a 256-d descriptor head."""

    def __init__(self, descriptor_dim: int = 256) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        # Attribute names are the state-dict keys of superpoint_v1.pth: do not rename.
        self.conv1a = nn.Conv2d(1, c1, kernel_size=3, stride=1, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, kernel_size=3, stride=1, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, kernel_size=3, stride=1, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, kernel_size=3, stride=1, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, kernel_size=3, stride=1, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, kernel_size=3, stride=1, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, kernel_size=3, stride=1, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, kernel_size=3, stride=1, padding=1)
        self.convPa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
        # 64 positions of an 8x8 cell plus one "no keypoint here" dustbin channel.
        self.convPb = nn.Conv2d(c5, CELL * CELL + 1, kernel_size=1, stride=1, padding=0)
        self.convDa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
        self.convDb = nn.Conv2d(c5, descriptor_dim, kernel_size=1, stride=1, padding=0)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) grey in [0, 1] -> (B, 128, H/8, W/8) shared features."""
        x = image
        for first, second in ((self.conv1a, self.conv1b), (self.conv2a, self.conv2b), (self.conv3a, self.conv3b)):
            x = F.relu(second(F.relu(first(x))))
            x = F.max_pool2d(x, kernel_size=2, stride=2)
        return F.relu(self.conv4b(F.relu(self.conv4a(x))))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) grey, H and W multiples of 8 -> keypoint probabilities (B, H, W) and
        L2-normalised dense descriptors (B, D, H/8, W/8)."""
        x = self.encode(image)
        logits = self.convPb(F.relu(self.convPa(x)))
        cells = torch.softmax(logits, dim=1)[:, :-1]  # drop the dustbin
        b, _, hc, wc = cells.shape
        # Channel k of cell (i, j) is pixel (8i + k // 8, 8j + k % 8).
        probabilities = cells.permute(0, 2, 3, 1).reshape(b, hc, wc, CELL, CELL)
        probabilities = probabilities.permute(0, 1, 3, 2, 4).reshape(b, hc * CELL, wc * CELL)
        descriptors = F.normalize(self.convDb(F.relu(self.convDa(x))), p=2, dim=1)
        return probabilities, descriptors


def load_superpoint_net(path: str | os.PathLike[str]) -> SuperPointNet:
    """A SuperPointNet with the weights in `path` (superpoint_v1.pth layout); ImpError if unusable."""
    state = load_tensors(path, "SuperPoint weights")
    if not isinstance(state, Mapping):
        raise ImpError(f"SuperPoint weights {path} hold a {type(state).__name__}, not a state dict")
    net = SuperPointNet()
    _check_state_dict(state, net.state_dict(), path)
    net.load_state_dict(state)
    return net.eval()


def _check_state_dict(state: Mapping, expected: Mapping, path: str | os.PathLike[str]) -> None:
    """Raise ImpError unless `state` has exactly the keys and tensor shapes of `expected`."""
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}")
        if unexpected:
            parts.append(f"unexpected {', '.join(map(str, unexpected[:4]))}{' ...' if len(unexpected) > 4 else ''}")
        raise ImpError(f"{path} is not a superpoint_v1.pth state dict: {'; '.join(parts)}")
    for key, reference in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor) or value.shape != reference.shape:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ImpError(f"{path}: {key} has shape {got}, expected {tuple(reference.shape)}")


def torch_device(device: str | torch.device) -> torch.device:
    """Parse a device name, refusing CUDA when it is not available."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ImpError(f"invalid torch device {device!r}: {exc}") from None
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise ImpError(f"device {device!r} requested but CUDA is not available; use --device cpu")
    return parsed


def sliding_max(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """The maximum over [i - radius, i + radius] along `dim`, beyond the borders -inf.

    The values of `F.max_pool2d(x, 2 r + 1, stride=1, padding=r)` along one axis, by maxima of
    shifted views whose span doubles (3 for r = 2): a square window is the maximum of its rows'
    maxima. On a 2-core CPU a 1024 x 683 window maximum took 1.2 ms this way against 47 ms for
    the square pool (r = 2).
    """
    size = 2 * radius + 1
    pad = [0, 0] * (x.dim() - 1 - dim % x.dim()) + [radius, radius]
    m = F.pad(x, pad, value=float("-inf"))
    span = 1  # m[i] is the maximum of `span` padded values from i on
    while 2 * span <= size:
        n = m.shape[dim] - span
        m = torch.maximum(m.narrow(dim, 0, n), m.narrow(dim, span, n))
        span *= 2
    if span < size:
        n = m.shape[dim] - (size - span)
        m = torch.maximum(m.narrow(dim, 0, n), m.narrow(dim, size - span, n))
    return m


def simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Zero every score that is not the maximum of its (2r+1)^2 window, in (B, H, W).

    Two extra rounds recover maxima that were only suppressed by a neighbour which is itself
    suppressed (as in SuperGlue's reference code).
    """

    def window_max(x: torch.Tensor) -> torch.Tensor:
        return sliding_max(sliding_max(x, radius, dim=-1), radius, dim=-2)

    zeros = torch.zeros_like(scores)
    is_max = scores == window_max(scores)
    for _ in range(2):
        suppressed = window_max(is_max.float()) > 0
        remaining = torch.where(suppressed, zeros, scores)
        new_max = remaining == window_max(remaining)
        is_max = is_max | (new_max & ~suppressed)
    return torch.where(is_max, scores, zeros)


def sample_descriptors(dense: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample (1, D, h, w) cell descriptors at (N, 2) pixel positions -> (N, D), unit norm.

    Cell (i, j) describes pixels 8i..8i+7, so its centre is pixel 8i + 3.5; with
    align_corners=False that is exactly `2 (x + 0.5) / (8 w) - 1` in grid units.
    """
    _, _, h, w = dense.shape
    size = xy.new_tensor([w * CELL, h * CELL])
    grid = (2.0 * (xy + 0.5) / size - 1.0).view(1, 1, -1, 2)
    sampled = F.grid_sample(dense, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return F.normalize(sampled[0, :, 0].t(), p=2, dim=1)


class SuperPoint:
    """Keypoints and 256-d descriptors from a SuperPointNet, in original image pixels."""

    name = "superpoint"
    descriptor_dim = 256
    #: It keeps the maxima above a score threshold (features.takes_detection_threshold).
    takes_detection_threshold = True

    def __init__(
        self,
        net: SuperPointNet,
        max_keypoints: int | None = 2048,
        device: str | torch.device = "cpu",
        nms_radius: int = 4,
        remove_borders: int = 4,
        detection_threshold: float = 0.005,
    ) -> None:
        self.device = torch_device(device)
        self.net = net.to(self.device).eval()
        self.max_keypoints = check_max_keypoints(max_keypoints)
        self.nms_radius = int(nms_radius)
        self.remove_borders = int(remove_borders)
        self.detection_threshold = float(detection_threshold)

    @classmethod
    def from_weights(cls, weights: str | os.PathLike[str] | None = None, **options) -> "SuperPoint":
        """Load `superpoint_v1.pth` (found by `find_superpoint_weights(weights)`)."""
        return cls(load_superpoint_net(find_superpoint_weights(weights)), **options)

    @classmethod
    def from_options(
        cls, max_keypoints: int | None = 2048, device: str = "cpu", weights: str | os.PathLike[str] | None = None,
        colour: bool = False, detection_threshold: float | None = None,
    ) -> "SuperPoint":
        """Registry constructor; SuperPoint reads grey images only, so `colour` is ignored, and a
        `detection_threshold` of None keeps the published 0.005."""
        threshold = {} if detection_threshold is None else {"detection_threshold": detection_threshold}
        return cls.from_weights(weights, max_keypoints=max_keypoints, device=device, **threshold)

    def extract(self, image: LoadedImage) -> Features:
        """Detect with NMS, drop border points, keep the top N, sample descriptors."""
        # The network sees whole cells only; the last <8 rows/columns are cropped away.
        h, w = (image.gray.shape[0] // CELL) * CELL, (image.gray.shape[1] // CELL) * CELL
        if h == 0 or w == 0:
            return Features.empty(image.original_size, self.descriptor_dim)
        tensor = torch.from_numpy(np.ascontiguousarray(image.gray[:h, :w], np.float32))
        with torch.inference_mode():
            probabilities, dense = self.net(tensor.to(self.device)[None, None])
            scores = simple_nms(probabilities, self.nms_radius)[0]
            scores = self._without_borders(scores)
            yx = torch.nonzero(scores > self.detection_threshold)
            if len(yx) == 0:
                return Features.empty(image.original_size, self.descriptor_dim)
            xy = yx.flip(1).float()
            values = scores[yx[:, 0], yx[:, 1]]
            # Rank on the CPU with explicit tie-breaking: torch.topk's order among ties is unspecified.
            order = rank_keypoints(xy.cpu().numpy(), values.cpu().numpy(), self.max_keypoints)
            keep = torch.from_numpy(order).to(self.device)
            xy, values = xy[keep], values[keep]
            descriptors = sample_descriptors(dense, xy)
        return Features(
            image.to_original(xy.cpu().numpy()).astype(np.float32),
            values.cpu().numpy().astype(np.float32),
            descriptors.cpu().numpy().astype(np.float32),
            image.original_size,
        )

    def _without_borders(self, scores: torch.Tensor) -> torch.Tensor:
        """Zero scores within `remove_borders` pixels of the edge, where padding fakes corners."""
        b = self.remove_borders
        if b <= 0:
            return scores
        scores = scores.clone()
        scores[:b] = 0
        scores[-b:] = 0
        scores[:, :b] = 0
        scores[:, -b:] = 0
        return scores
