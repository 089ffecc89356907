"""The IMP network: keypoint encoder, T blocks of shared self + cross attention, a matching head per block.

The module is pure: it keeps no state between calls. The test-time loop (early stop,
pose estimation, pooling) lives in `impcli.pipeline`; here are only the parts, which that
loop and the trainer compose: `encode`, `block`, `assign`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable, ClassVar, cast

import torch
from torch import nn
from torch.nn import functional as F

from ..errors import ImpError
from ..safe_torch import load_tensors
from .sinkhorn import ACCUMULATE, log_optimal_transport, sinkhorn
from .workspace import Workspace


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
    # How the network computes, not what it is (so not written to weights files): True runs
    # Sinkhorn in its scaling form at inference and fused attention wherever the probabilities
    # are not read; False is the reference float32 path they are tested against (log-domain
    # Sinkhorn, every attention matrix materialised). The same weights give the same matches
    # to float32 rounding either way (tests/test_speed_paths.py).
    fast: bool = True
    #: The assignment is an optimal transport (Sinkhorn): pose-guided matching may transport
    #: again inside its band (`MatcherOptions.guided_renormalize`).
    transport: ClassVar[bool] = True

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["encoder_layers"] = list(self.encoder_layers)
        del d["fast"]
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
        if not isinstance(self.fast, bool):
            raise ImpError(f"IMP config fast must be true or false, got {self.fast!r}")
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
        nn.init.zeros_(cast(nn.Linear, self.encoder[-1]).weight)
        nn.init.zeros_(cast(nn.Linear, self.encoder[-1]).bias)

    def forward(self, kpts_normalized: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        return self.encoder(torch.cat([kpts_normalized, scores.unsqueeze(-1)], -1))


def _softmax_in_place(logits: torch.Tensor) -> torch.Tensor:
    """softmax over the last dimension, written over `logits`: one N x M buffer, one fused pass.

    ATen's softmax kernel reads each row before it writes it, so its out= form may alias its
    input (tests/test_speed_paths.py checks it against torch.softmax). Where that operator is
    missing, the same in place with four passes.
    """
    softmax_out = getattr(getattr(torch.ops.aten, "_softmax", None), "out", None)
    if softmax_out is not None:
        return softmax_out(logits, -1, False, out=logits)
    logits -= logits.amax(-1, keepdim=True)
    logits.exp_()
    logits /= logits.sum(-1, keepdim=True)
    return logits


#: Rows of the large matrices the fast path forms start on a multiple of this many entries.
ROW_ALIGNMENT = 8


def aligned(columns: int) -> int:
    """The row length (at least `columns`, a multiple of ROW_ALIGNMENT) a formed matrix is stored with.

    A matrix product whose output rows are not 32-byte aligned ran at about half speed with
    torch's CPU BLAS (2 cores, AVX2: q k^T at 1694 x 1694 keypoints 13.39 ms, at 1712 x 1712
    6.66 ms; `tools/time_products.py`, docs/performance.md), and EIMP's pooling leaves sets of any size. So such
    matrices are written into rows padded to the next multiple of 8 and handed on as views of
    their first `columns` entries; the padding holds nothing anyone reads, and the values are
    those of the unpadded matrices.
    """
    return -(-columns // ROW_ALIGNMENT) * ROW_ALIGNMENT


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

    def project(self, x: torch.Tensor, source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries of x and keys of source, split into heads: (B, H, N, D/H), (B, H, M, D/H)."""
        return self.split(self.q(x)), self.split(self.k(source))

    def probabilities(self, q: torch.Tensor, k: torch.Tensor, fast: bool = True,
                      out: torch.Tensor | None = None) -> torch.Tensor:
        """(B, H, N, D/H), (B, H, M, D/H) -> probabilities (B, H, N, M).

        Fast inference: a view of rows `aligned(M)` long, written into `out` if given (shape
        (B, H, N, aligned(M)))."""
        if torch.is_grad_enabled():
            return ((q / math.sqrt(q.shape[-1])) @ k.transpose(-1, -2)).softmax(-1)
        # Inference: softmax in place, one N x M buffer instead of three (1 GB each at 8k points).
        if fast:
            scaled = q / math.sqrt(q.shape[-1])
            keys = k.shape[2]
            columns = aligned(keys)
            if columns != keys:  # zero keys in the padding, whose logits are then set to -inf
                k = torch.cat([k, k.new_zeros(*k.shape[:2], columns - keys, k.shape[3])], 2)
            logits = scaled @ k.transpose(-1, -2) if out is None else torch.matmul(scaled, k.transpose(-1, -2), out=out)
            if columns != keys:
                logits[..., keys:] = -math.inf
            return _softmax_in_place(logits)[..., :keys]
        logits = (q / math.sqrt(q.shape[-1])) @ k.transpose(-1, -2)
        logits -= logits.amax(-1, keepdim=True)
        logits.exp_()
        logits /= logits.sum(-1, keepdim=True)
        return logits

    def forward(self, x: torch.Tensor, source: torch.Tensor, fast: bool = True) -> torch.Tensor:
        """(B, N, D), (B, M, D) -> probabilities (B, H, N, M)."""
        return self.probabilities(*self.project(x, source), fast=fast)


def received_attention(prob: torch.Tensor, fast: bool = False) -> torch.Tensor:
    """Attention each key receives, averaged over heads and queries, normalised to sum 1.

    prob: (1, H, N_queries, N_keys) -> (N_keys,), in float32 whatever the probabilities' type.
    fast (float32 probabilities): the sums as one matrix-vector product, which reads the matrix
    once in order (at 2k keypoints twice as quick as the reduction over two dimensions; the
    scores agree to ~1e-6 of themselves).
    """
    h, queries, keys = prob.shape[1:]
    rows = _rows_of(prob[0])
    if fast and prob.dtype == torch.float32 and rows is not None:
        score = torch.mv(rows.t(), prob.new_ones(h * queries))
    else:
        score = prob[0].mean(dim=(0, 1), dtype=torch.float32)
    return score / score.sum().clamp_min(1e-12)


def _rows_of(matrices: torch.Tensor) -> torch.Tensor | None:
    """(H, N, M) matrices stored as H * N rows one stride apart (contiguous, or the padded rows of
    `aligned`) as one (H * N, M) view; None if they are not."""
    h, n, m = matrices.shape
    row = matrices.stride(1)
    if matrices.stride(2) != 1 or row < m or matrices.stride(0) != n * row:
        return None
    return matrices.as_strided((h * n, m), (row, 1))


class KeyScores:
    """The reduce EIMP's pooling asks of a block: `received_attention` of each attention matrix.

    A block given this (rather than any other function) knows that only the per-key scores are
    read, so in bfloat16 on the CPU it computes them with fused kernels and never forms the
    matrices (`fused_key_scores`); otherwise it forms each matrix and reduces it.
    """

    def __init__(self, fast: bool = True):
        self.fast = fast

    def __call__(self, prob: torch.Tensor) -> torch.Tensor:
        return received_attention(prob, self.fast)


#: bfloat16 sets are padded to a multiple of this many keypoints for the fused CPU kernel (`_flash`).
FLASH_BUCKET = 64


def _flash(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
           scale: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """softmax(q k^T * scale) v and each query's log-sum-exp of those logits (float32), from
    PyTorch's fused CPU kernel; scale 1/sqrt(d) unless given.

    bfloat16: the kernel builds its matrix-unit code for each size it meets, and a call on a
    size not seen before took 2-2.5x as long at 2k keypoints; every pair has its own sizes,
    and EIMP's pooling makes new ones every block. So both sets are padded to a multiple of
    FLASH_BUCKET: padded keys get a logit of -30000 through one extra channel (1 in every
    query, 0 in real keys), padded queries are dropped. (Measured interleaved on varying
    sizes, this paid for `fused_key_scores`, whose channel counts are unusual, and cost time
    for plain fused attention, which therefore stays unpadded.)
    """
    scale = 1 / math.sqrt(q.shape[-1]) if scale is None else scale
    flash = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    if q.dtype != torch.bfloat16:
        return tuple(flash(q, k, v, 0.0, False, scale=scale)[:2])
    (b, h, n, d), m = q.shape, k.shape[2]
    rows, cols = -(-n // FLASH_BUCKET) * FLASH_BUCKET, -(-m // FLASH_BUCKET) * FLASH_BUCKET
    qp, kp, vp = q.new_zeros(b, h, rows, d + 1), k.new_zeros(b, h, cols, d + 1), v.new_zeros(b, h, cols, d + 1)
    qp[..., :n, :d], kp[..., :m, :d], vp[..., :m, :d] = q, k, v
    qp[..., d] = 1.0
    kp[..., m:, d] = -30000.0 / scale
    out, lse = flash(qp, kp, vp, 0.0, False, scale=scale)[:2]
    return out[..., :n, :d], lse[..., :n]


def _has_cpu_flash() -> bool:
    return hasattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu")


def fused_key_scores_pay(q: torch.Tensor) -> bool:
    """Is `fused_key_scores` the quicker way to the key scores for these queries?

    Only for bfloat16 on the CPU: there the fused kernels run on the matrix units, while a
    formed bf16 matrix is softmaxed and reduced at memory speed (measured at 2k keypoints:
    about 15 ms against 39 ms per layer and image). In float32 the fused kernel is compute-bound
    and its two extra passes cost more than forming the matrix.
    """
    return q.dtype == torch.bfloat16 and q.device.type == "cpu" and not torch.is_grad_enabled() and _has_cpu_flash()


def fused_key_scores(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The attention output softmax(q k^T / sqrt(d)) v and `received_attention` of those
    probabilities, without forming the (B, H, N, M) matrix.

    Key j receives sum_i exp(l_ij - lse_i), with l = q k^T / sqrt(d) and lse_i the log-sum-exp
    of query i's row, which the first fused pass returns. That sum is itself a log-sum-exp: of
    key j's logits against the queries, shifted by -lse_i. The shift rides in two extra
    channels (lse split into a bfloat16 head and its remainder, so it keeps float32's
    precision), and a second fused pass with the keys as queries returns log(sum) per key.
    """
    out, lse = _flash(q, k, v)
    scale = 1 / math.sqrt(q.shape[-1])
    c = torch.tensor(1 / scale, dtype=q.dtype).item()  # the extra query channel, exact in q's type
    shift = lse / (c * scale)
    head = shift.to(q.dtype)
    rest = (shift - head.float()).to(q.dtype)
    queries = torch.cat([k, k.new_full((*k.shape[:3], 2), c)], -1)
    keys = torch.cat([q, -head[..., None], -rest[..., None]], -1)
    _, lse_keys = _flash(queries, keys, torch.zeros_like(keys), scale=scale)
    score = lse_keys[0].exp().sum(0)
    return out, score / score.sum().clamp_min(1e-12)


class MessagePass(nn.Module):
    """x <- x + MLP([x || merge(A @ V(source))]) for given attention probabilities A."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.value = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = mlp([2 * dim, 2 * dim, dim])
        # A residual branch that starts at zero: an untrained block is the identity.
        nn.init.zeros_(cast(nn.Linear, self.mlp[-1]).weight)
        nn.init.zeros_(cast(nn.Linear, self.mlp[-1]).bias)

    def values(self, source: torch.Tensor) -> torch.Tensor:
        """V(source) split into heads: (B, H, M, D/H)."""
        b, m, d = source.shape
        return self.value(source).view(b, m, self.heads, d // self.heads).transpose(1, 2)

    def update(self, x: torch.Tensor, message: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """x plus the residual of the per-head messages (B, H, N, D/H).

        fast (float32 inference): the merge layer folded into the MLP's first layer,
        W [x || merge(m)] + c = W_x x + (W_m M) m + (W_m b + c), which saves a linear layer, the
        concatenation and a copy per pass; the same update to float32 rounding.
        """
        b, n, d = x.shape
        message = message.transpose(1, 2).reshape(b * n, d)
        if not (fast and x.dtype == torch.float32 and not torch.is_grad_enabled()
                and not torch.is_autocast_enabled(x.device.type)):
            return x + self.mlp(torch.cat([x, self.merge(message.view(b, n, d))], -1))
        first, norm, relu, last = self.mlp
        first = cast(nn.Linear, first)  # mlp(): Linear, LayerNorm, ReLU, Linear
        w_x, w_m = first.weight[:, :d], first.weight[:, d:]
        hidden = torch.addmm(torch.addmv(first.bias, w_m, self.merge.bias), x.reshape(b * n, d), w_x.t())
        hidden.addmm_(message, (w_m @ self.merge.weight).t())
        hidden = norm(hidden).relu_()
        return x + last(hidden).view(b, n, d)

    def forward(self, x: torch.Tensor, source: torch.Tensor, prob: torch.Tensor, fast: bool = False) -> torch.Tensor:
        return self.update(x, prob @ self.values(source), fast)

    def fused(self, x: torch.Tensor, source: torch.Tensor, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """`forward` with the probabilities of (q, k) never materialised (fused attention, which
        on the CPU works in tiles that stay in cache); the same update to float32 rounding."""
        return self.update(x, F.scaled_dot_product_attention(q, k, self.values(source)), fast=True)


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
        self, x0: torch.Tensor, x1: torch.Tensor, probabilities: bool = True, fast: bool = True,
        workspace: Workspace | None = None, key_scores: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Returns updated x0, x1 and the attention probabilities A0 (queries x0), A1 (queries x1).

        probabilities=False (with fast): nothing will read A0, A1, so they are never formed; each
        pass runs fused attention on the same queries and keys (the attention is the same
        matrix in both passes, only the values change), and A0, A1 come back as None.
        workspace (fast inference): A0, A1 are written into its slots "attention0" and "attention1",
        so they are valid only until the next layer that uses the same workspace.
        key_scores (fast): only `received_attention` of A0, A1 will be read; where
        `fused_key_scores_pay`, those (N,) scores come back in place of the matrices.
        """
        src0, src1 = (x1, x0) if self.cross else (x0, x1)
        (q0, k0), (q1, k1) = self.attention.project(x0, src0), self.attention.project(x1, src1)
        if fast and key_scores and fused_key_scores_pay(q0):
            return self._with_fused_key_scores(x0, x1, (q0, k0), (q1, k1))
        if fast and not probabilities:
            for message_pass in cast("list[MessagePass]", self.passes):
                x0, x1 = message_pass.fused(x0, src0, q0, k0), message_pass.fused(x1, src1, q1, k1)
                src0, src1 = (x1, x0) if self.cross else (x0, x1)
            return x0, x1, None, None
        out0 = out1 = None
        if workspace is not None and fast and not torch.is_grad_enabled():
            b, h = q0.shape[:2]
            out0 = workspace.take("attention0", (b, h, q0.shape[2], aligned(k0.shape[2])), q0.dtype, q0.device)
            out1 = workspace.take("attention1", (b, h, q1.shape[2], aligned(k1.shape[2])), q1.dtype, q1.device)
        a0 = self.attention.probabilities(q0, k0, fast, out0)
        a1 = self.attention.probabilities(q1, k1, fast, out1)
        for message_pass in cast("list[MessagePass]", self.passes):
            x0, x1 = message_pass(x0, src0, a0, fast), message_pass(x1, src1, a1, fast)
            src0, src1 = (x1, x0) if self.cross else (x0, x1)
        return x0, x1, a0, a1

    def _with_fused_key_scores(
        self, x0: torch.Tensor, x1: torch.Tensor, qk0: tuple[torch.Tensor, torch.Tensor],
        qk1: tuple[torch.Tensor, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """`forward` for key_scores with fused kernels: the first pass also yields the scores."""
        src0, src1 = (x1, x0) if self.cross else (x0, x1)
        first, *rest = cast("list[MessagePass]", self.passes)
        m0, s0 = fused_key_scores(*qk0, first.values(src0))
        m1, s1 = fused_key_scores(*qk1, first.values(src1))
        x0, x1 = first.update(x0, m0, fast=True), first.update(x1, m1, fast=True)
        for message_pass in rest:
            src0, src1 = (x1, x0) if self.cross else (x0, x1)
            x0, x1 = message_pass.fused(x0, src0, *qk0), message_pass.fused(x1, src1, *qk1)
        return x0, x1, s0, s1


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


#: What a block does with its attention probabilities: a function of each matrix, or None
#: when nothing reads them (then they are not even formed, with the fast path).
Reduce = Callable[[torch.Tensor], Any] | None


class Block(nn.Module):
    """Self-attention, then cross-attention, with the same weights for both images."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attention = SharedAttention(dim, heads, cross=False)
        self.cross_attention = SharedAttention(dim, heads, cross=True)

    def forward(
        self, x0: torch.Tensor, x1: torch.Tensor, reduce: Reduce = _keep_all, fast: bool = True,
        workspace: Workspace | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, BlockAttention]:
        """`reduce` is applied to each attention matrix as soon as its layer is done, so that the
        full (N x N) matrices of the self layer are freed before the cross layer makes its own.
        reduce=None: the probabilities are not wanted (every field of the BlockAttention is None).
        workspace: memory the matrices are written into (both layers use the same), for a `reduce`
        that keeps nothing of the matrix it is given (`KeyScores`, which a fused layer may
        honour without forming the matrices at all)."""
        wanted = reduce is not None
        apply = reduce if reduce is not None else _discard
        key_scores = isinstance(reduce, KeyScores)
        x0, x1, s0, s1 = self.self_attention(x0, x1, wanted, fast, workspace, key_scores)
        s0, s1 = _reduced(apply, s0), _reduced(apply, s1)
        x0, x1, c0, c1 = self.cross_attention(x0, x1, wanted, fast, workspace, key_scores)
        return x0, x1, BlockAttention(s0, s1, _reduced(apply, c0), _reduced(apply, c1))


def _discard(_: torch.Tensor | None) -> None:
    return None


def _reduced(apply: Callable[[torch.Tensor], Any], attention: torch.Tensor | None) -> Any:
    """`apply` of an attention matrix; key scores (N,) that a fused layer made are kept as they are,
    and None (no matrix was formed) stays None."""
    return attention if attention is None or attention.dim() == 1 else apply(attention)


class MatchAssignment(nn.Module):
    """Per-block projection, scores <f0, f1> / sqrt(D), a learnable dustbin, then Sinkhorn."""

    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Linear(dim, dim)
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        # Identity projection: with zero residuals the head is plain descriptor matching. Set as
        # zeros and a unit diagonal rather than with nn.init.eye_: on the meta device, where
        # `load_weights` builds a network to check a file's shapes, eye_ has no kernel of its
        # own and imports torch's compiler stack for a decomposition (1.7 s of every command).
        nn.init.zeros_(self.proj.weight)
        with torch.no_grad():
            self.proj.weight.diagonal().fill_(1.0)
        nn.init.zeros_(self.proj.bias)

    def scores(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        f0, f1 = self.proj(x0), self.proj(x1)
        return f0 @ f1.transpose(1, 2) / math.sqrt(f0.shape[-1])

    def couplings(self, x0: torch.Tensor, x1: torch.Tensor, workspace: Workspace | None = None) -> torch.Tensor:
        """`scores` with the dustbin row and column, (B, m+1, n+1), made in place: the product is
        written straight into the bordered matrix instead of being copied there (inference),
        in the workspace's slot "assignment" if one is given. The rows are `aligned(n + 1)`
        long, and the result is a view of their first n + 1 entries."""
        f0, f1 = self.proj(x0), self.proj(x1)
        (b, m, d), n = f0.shape, f1.shape[1]
        shape = (b, m + 1, aligned(n + 1))
        padded = f0.new_empty(shape) if workspace is None else workspace.take("assignment", shape, f0.dtype, f0.device)
        out = padded[:, :, :n + 1]
        torch.matmul(f0 / math.sqrt(d), f1.transpose(1, 2), out=out[:, :m, :n])
        out[:, m, :] = self.dustbin
        out[:, :m, n] = self.dustbin
        return out

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, iterations: int, fast: bool = True,
                workspace: Workspace | None = None, accumulate: torch.dtype = ACCUMULATE) -> torch.Tensor:
        """Log assignment (B, m+1, n+1). With a workspace (fast inference), it lives in the slot
        "assignment": valid until the next call with the same workspace. accumulate: the fast
        Sinkhorn's kernel type (`models.sinkhorn.scaling_sinkhorn`)."""
        if fast and not torch.is_grad_enabled():
            return sinkhorn(self.couplings(x0, x1, workspace), iterations, fast, workspace=workspace, overwrite=True,
                            accumulate=accumulate)
        return log_optimal_transport(self.scores(x0, x1), self.dustbin, iterations, fast)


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
        self, index: int, x0: torch.Tensor, x1: torch.Tensor, reduce: Reduce = _keep_all, fast: bool | None = None,
        workspace: Workspace | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, BlockAttention]:
        """Block `index` on both feature sets; `reduce` and `workspace` as in `Block.forward`; fast:
        the config's path unless given (a caller comparing both paths passes it)."""
        return self.blocks[index](x0, x1, reduce, self.config.fast if fast is None else fast, workspace)

    def assign(self, index: int, x0: torch.Tensor, x1: torch.Tensor, iterations: int | None = None,
               fast: bool | None = None, workspace: Workspace | None = None,
               accumulate: torch.dtype = ACCUMULATE) -> torch.Tensor:
        """Log assignment (B, m+1, n+1) of block `index` (`MatchAssignment.forward`)."""
        return self.assignments[index](x0, x1, iterations or self.config.sinkhorn_iterations,
                                       self.config.fast if fast is None else fast, workspace, accumulate)

    def forward(self, data: dict[str, torch.Tensor], num_blocks: int | None = None) -> list[torch.Tensor]:
        """All blocks, for training: the log assignment after every block (attention not kept)."""
        x0 = self.encode(data["keypoints0"], data["scores0"], data["descriptors0"], data["size0"])
        x1 = self.encode(data["keypoints1"], data["scores1"], data["descriptors1"], data["size1"])
        outputs = []
        for t in range(num_blocks or self.config.num_blocks):
            x0, x1, _ = self.block(t, x0, x1, None)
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
        tensor = state[name]
        if tuple(tensor.shape) != shape:
            raise ImpError(f"{path} does not fit the IMP network its config describes: tensor {name!r} has "
                           f"shape {tuple(tensor.shape)}, the config needs {shape}")
        if tensor.is_complex():
            raise ImpError(f"bad matcher weights {path}: tensor {name!r} holds {tensor.dtype}, not real numbers")
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            # A diverged training run saves NaN: the network would match nothing, silently.
            raise ImpError(f"bad matcher weights {path}: tensor {name!r} holds NaN or infinite values")


def load_model(path: str | Path, device: str | torch.device = "cpu") -> IMP:
    """The network of a weights file (``load_weights`` without the metadata)."""
    return load_weights(path, device)[0]
