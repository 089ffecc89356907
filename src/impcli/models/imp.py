"""The IMP network: keypoint encoder, T blocks of shared self + cross attention, a matching head per block.

The module is pure: it keeps no state between calls. The test-time loop (early stop,
pose estimation, pooling) lives in `impcli.pipeline`; here are only the parts, which that
loop and the trainer compose: `encode`, `block`, `assign`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from ..errors import ImpError
from ..safe_torch import load_tensors
from .sinkhorn import log_optimal_transport


@dataclass
class IMPConfig:
    """Everything that defines the network and its matching thresholds."""

    features: str = "rootsift"
    descriptor_dim: int = 128
    num_heads: int = 4
    num_blocks: int = 9
    encoder_layers: tuple[int, ...] = (32, 64, 128, 256)
    sinkhorn_iterations: int = 10
    match_threshold: float = 0.2  # theta_m
    # Multiplies the (unit-norm) input descriptors so that the untrained network already
    # matches like a sharp descriptor matcher: <25 d0, 25 d1> / sqrt(128) spans ~55 logits.
    descriptor_scale: float = 25.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["encoder_layers"] = list(self.encoder_layers)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "IMPConfig":
        """The config stored in a weights file, refused (ImpError) unless every value is sane.

        A file may come from anyone: a config asking for a width of a million would have
        the network allocate terabytes before its tensors are even compared.
        """
        if not isinstance(d, dict):
            raise ImpError(f"the IMP config must be a mapping, not a {type(d).__name__}")
        known = {f.name for f in fields(IMPConfig)}
        unknown = set(d) - known
        if unknown:
            raise ImpError(f"unknown IMP config fields: {sorted(unknown)}")
        d = dict(d)
        if "encoder_layers" in d:
            if not isinstance(d["encoder_layers"], (list, tuple)):
                raise ImpError("IMP config encoder_layers must be a list of layer widths")
            d["encoder_layers"] = tuple(d["encoder_layers"])
        config = IMPConfig(**d)
        config.check()
        return config

    def check(self) -> None:
        """ImpError naming the first value outside the range any real network uses."""
        def whole(name: str, value: Any, low: int, high: int) -> None:
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ImpError(f"IMP config {name} must be a whole number in {low}..{high}, got {value!r}")

        if not isinstance(self.features, str):
            raise ImpError(f"IMP config features must be a name, got {self.features!r}")
        whole("descriptor_dim", self.descriptor_dim, 1, MAX_WIDTH)
        whole("num_heads", self.num_heads, 1, 64)
        if self.descriptor_dim % self.num_heads:
            raise ImpError(f"IMP config descriptor_dim {self.descriptor_dim} is not a multiple of "
                           f"num_heads {self.num_heads}")
        whole("num_blocks", self.num_blocks, 1, 64)
        if not 1 <= len(self.encoder_layers) <= 16:
            raise ImpError(f"IMP config encoder_layers must list 1..16 widths, got {len(self.encoder_layers)}")
        for width in self.encoder_layers:
            whole("encoder_layers width", width, 1, MAX_WIDTH)
        whole("sinkhorn_iterations", self.sinkhorn_iterations, 0, 1000)
        for name, value, low, high in (("match_threshold", self.match_threshold, 0.0, 1.0),
                                       ("descriptor_scale", self.descriptor_scale, 0.0, 1e6)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ImpError(f"IMP config {name} must be a number in {low:g}..{high:g}, got {value!r}")


#: The widest layer a weights file may ask for (the shipped network's is 256).
MAX_WIDTH = 4096


def mlp(channels: list[int]) -> nn.Sequential:
    """Linear layers with LayerNorm + ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(nn.Linear(channels[i - 1], channels[i]))
        if i < len(channels) - 1:
            layers += [nn.LayerNorm(channels[i]), nn.ReLU()]
    return nn.Sequential(*layers)


def normalize_keypoints(kpts: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(p - size/2) / (0.7 * max(size)); kpts (B, N, 2) pixels, size (B, 2) as (w, h)."""
    size = size.to(kpts)
    center = size / 2
    scale = 0.7 * size.max(-1).values
    return (kpts - center[:, None, :]) / scale[:, None, None]


class KeypointEncoder(nn.Module):
    """MLP on (x, y, score), added to the descriptor."""

    def __init__(self, dim: int, layers: tuple[int, ...]):
        super().__init__()
        self.encoder = mlp([3, *layers, dim])
        # Zero at initialisation: the network starts from the descriptors themselves.
        nn.init.zeros_(self.encoder[-1].weight)
        nn.init.zeros_(self.encoder[-1].bias)

    def forward(self, kpts_normalized: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        return self.encoder(torch.cat([kpts_normalized, scores.unsqueeze(-1)], -1))


class Attention(nn.Module):
    """Multi-head attention probabilities softmax(q k^T / sqrt(d)), returned, not hidden."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """(B, N, D), (B, M, D) -> probabilities (B, H, N, M)."""
        q, k = self.split(self.q(x)), self.split(self.k(source))
        logits = (q / math.sqrt(q.shape[-1])) @ k.transpose(-1, -2)
        if torch.is_grad_enabled():
            return logits.softmax(-1)
        # Inference: softmax in place, one N x M buffer instead of three (1 GB each at 8k points).
        logits -= logits.amax(-1, keepdim=True)
        logits.exp_()
        logits /= logits.sum(-1, keepdim=True)
        return logits


class MessagePass(nn.Module):
    """x <- x + MLP([x || merge(A @ V(source))]) for given attention probabilities A."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.value = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = mlp([2 * dim, 2 * dim, dim])
        # A residual branch that starts at zero: an untrained block is the identity.
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor, source: torch.Tensor, prob: torch.Tensor) -> torch.Tensor:
        b, m, d = source.shape
        v = self.value(source).view(b, m, self.heads, d // self.heads).transpose(1, 2)
        message = (prob @ v).transpose(1, 2).reshape(b, -1, d)
        return x + self.mlp(torch.cat([x, self.merge(message)], -1))


class SharedAttention(nn.Module):
    """One attention computation per image, used by two message passes (paper eq. 3).

    For cross attention, the updates of both images read the other's PRE-update features.
    """

    def __init__(self, dim: int, heads: int, cross: bool, passes: int = 2):
        super().__init__()
        self.cross = cross
        self.attention = Attention(dim, heads)
        self.passes = nn.ModuleList(MessagePass(dim, heads) for _ in range(passes))

    def forward(
        self, x0: torch.Tensor, x1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns updated x0, x1 and the attention probabilities A0 (queries x0), A1 (queries x1)."""
        src0, src1 = (x1, x0) if self.cross else (x0, x1)
        a0, a1 = self.attention(x0, src0), self.attention(x1, src1)
        for message_pass in self.passes:
            x0, x1 = message_pass(x0, src0, a0), message_pass(x1, src1, a1)
            src0, src1 = (x1, x0) if self.cross else (x0, x1)
        return x0, x1, a0, a1


@dataclass
class BlockAttention:
    """Attention of one block: self and cross, queries in image 0 and image 1.

    Each field holds the probabilities (B, H, N_queries, N_keys), or what the block's `reduce`
    made of them (e.g. per-key scores), or None.
    """

    self0: Any
    self1: Any
    cross0: Any  # queries in image 0, keys in image 1
    cross1: Any  # queries in image 1, keys in image 0


def _keep_all(prob: torch.Tensor) -> torch.Tensor:
    return prob


class Block(nn.Module):
    """Self-attention, then cross-attention, with the same weights for both images."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attention = SharedAttention(dim, heads, cross=False)
        self.cross_attention = SharedAttention(dim, heads, cross=True)

    def forward(
        self, x0: torch.Tensor, x1: torch.Tensor, reduce: Callable[[torch.Tensor], Any] = _keep_all
    ) -> tuple[torch.Tensor, torch.Tensor, BlockAttention]:
        """`reduce` is applied to each attention matrix as soon as its layer is done, so that the
        full (N x N) matrices of the self layer are freed before the cross layer makes its own."""
        x0, x1, s0, s1 = self.self_attention(x0, x1)
        s0, s1 = reduce(s0), reduce(s1)
        x0, x1, c0, c1 = self.cross_attention(x0, x1)
        return x0, x1, BlockAttention(s0, s1, reduce(c0), reduce(c1))


class MatchAssignment(nn.Module):
    """Per-block projection, scores <f0, f1> / sqrt(D), a learnable dustbin, then Sinkhorn."""

    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Linear(dim, dim)
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        # Identity projection: with zero residuals the head is plain descriptor matching.
        nn.init.eye_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def scores(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        f0, f1 = self.proj(x0), self.proj(x1)
        return f0 @ f1.transpose(1, 2) / math.sqrt(f0.shape[-1])

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, iterations: int) -> torch.Tensor:
        return log_optimal_transport(self.scores(x0, x1), self.dustbin, iterations)


class IMP(nn.Module):
    """The network. Inputs per image: keypoints (B, N, 2) px, scores (B, N), descriptors (B, N, D), size (B, 2)."""

    def __init__(self, config: IMPConfig | None = None):
        super().__init__()
        self.config = config or IMPConfig()
        c = self.config
        if c.descriptor_dim % c.num_heads:
            raise ImpError("descriptor_dim must be divisible by num_heads")
        self.encoder = KeypointEncoder(c.descriptor_dim, c.encoder_layers)
        self.blocks = nn.ModuleList(Block(c.descriptor_dim, c.num_heads) for _ in range(c.num_blocks))
        self.assignments = nn.ModuleList(MatchAssignment(c.descriptor_dim) for _ in range(c.num_blocks))

    def encode(
        self, kpts: torch.Tensor, scores: torch.Tensor, descriptors: torch.Tensor, size: torch.Tensor
    ) -> torch.Tensor:
        """Descriptor + positional encoding: the input of the first block."""
        d = descriptors * self.config.descriptor_scale
        return d + self.encoder(normalize_keypoints(kpts, size), scores)

    def block(
        self, index: int, x0: torch.Tensor, x1: torch.Tensor, reduce: Callable[[torch.Tensor], Any] = _keep_all
    ) -> tuple[torch.Tensor, torch.Tensor, BlockAttention]:
        return self.blocks[index](x0, x1, reduce)

    def assign(self, index: int, x0: torch.Tensor, x1: torch.Tensor, iterations: int | None = None) -> torch.Tensor:
        """Log assignment (B, m+1, n+1) of block `index`."""
        return self.assignments[index](x0, x1, iterations or self.config.sinkhorn_iterations)

    def forward(self, data: dict[str, torch.Tensor], num_blocks: int | None = None) -> list[torch.Tensor]:
        """All blocks, for training: the log assignment after every block."""
        x0 = self.encode(data["keypoints0"], data["scores0"], data["descriptors0"], data["size0"])
        x1 = self.encode(data["keypoints1"], data["scores1"], data["descriptors1"], data["size1"])
        outputs = []
        for t in range(num_blocks or self.config.num_blocks):
            x0, x1, _ = self.block(t, x0, x1)
            outputs.append(self.assign(t, x0, x1))
        return outputs


def save_model(model: IMP, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Weights file: config, state dict and free-form metadata (training run, data)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"config": model.config.to_dict(), "state_dict": model.state_dict(), "meta": meta or {}}, tmp)
    tmp.replace(path)


def load_weights(path: str | Path, device: str | torch.device = "cpu") -> tuple[IMP, dict[str, Any]]:
    """The one way weights are read: the network and its stored metadata, from one read.

    Any problem with the file is an ImpError.
    """
    path = Path(path)
    if not path.is_file():
        raise ImpError(f"matcher weights not found: {path}")
    blob = load_tensors(path, "matcher weights")
    if not isinstance(blob, dict):
        raise ImpError(f"{path} is not an impcli matcher weights file (it holds a {type(blob).__name__}, not a dict)")
    for key in ("config", "state_dict"):
        if key not in blob:
            raise ImpError(f"{path} is not an impcli matcher weights file (missing key {key!r})")
    try:
        config = IMPConfig.from_dict(blob["config"])
    except (ImpError, TypeError) as exc:
        raise ImpError(f"bad matcher weights {path}: {exc}") from None
    _check_tensors(path, config, blob["state_dict"])
    model = IMP(config)
    model.load_state_dict(blob["state_dict"])
    meta = blob.get("meta", {})
    return model.to(device).eval(), dict(meta) if isinstance(meta, dict) else {}


def _check_tensors(path: Path, config: IMPConfig, state: Any) -> None:
    """The file's tensors must be exactly the network's, compared before anything is allocated.

    The network is built on the meta device (shapes only, no memory), so a file whose
    config and tensors disagree costs nothing to refuse.
    """
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ImpError(f"bad matcher weights {path}: state_dict is not a mapping of names to tensors")
    with torch.device("meta"):
        expected = {name: tuple(t.shape) for name, t in IMP(config).state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        example = (missing or unexpected)[0]
        raise ImpError(f"{path} does not fit the IMP network its config describes: {len(missing)} missing and "
                       f"{len(unexpected)} unexpected tensors (e.g. {example!r})")
    for name, shape in expected.items():
        if tuple(state[name].shape) != shape:
            raise ImpError(f"{path} does not fit the IMP network its config describes: tensor {name!r} has "
                           f"shape {tuple(state[name].shape)}, the config needs {shape}")


def load_model(path: str | Path, device: str | torch.device = "cpu") -> IMP:
    """The network of a weights file (``load_weights`` without the metadata)."""
    return load_weights(path, device)[0]
