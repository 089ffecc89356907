"""The IMP network: Sinkhorn marginals, residual structure, attention, weights files."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from impcli import ImpError
from impcli.models.imp import IMP, BlockAttention, IMPConfig, load_model, save_model
from impcli.models.pooling import adaptive_pooling, received_attention
from impcli.models.sinkhorn import log_optimal_transport, matchability, mutual_matches


def random_inputs(n0: int, n1: int, dim: int = 128, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    data = {}
    for i, n in ((0, n0), (1, n1)):
        data[f"keypoints{i}"] = torch.rand(1, n, 2, generator=g) * 500
        data[f"scores{i}"] = torch.rand(1, n, generator=g)
        data[f"descriptors{i}"] = torch.nn.functional.normalize(torch.rand(1, n, dim, generator=g), dim=-1)
        data[f"size{i}"] = torch.tensor([[640.0, 480.0]])
    return data


@pytest.mark.parametrize("m, n", [(7, 13), (20, 5), (9, 9)])
def test_sinkhorn_marginals_are_balanced(m: int, n: int) -> None:
    scores = torch.randn(2, m, n, dtype=torch.float64)
    log_p = log_optimal_transport(scores, torch.tensor(0.5, dtype=torch.float64), iterations=200)
    p = log_p.exp()
    # Rows of real keypoints sum to 1 and the dustbin row to n; columns likewise with m.
    # (The marginals are divided by m + n internally and log_p is scaled back by it.)
    rows, cols = p.sum(2), p.sum(1)
    assert torch.allclose(rows[:, :m], torch.ones(2, m, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(rows[:, m], torch.full((2,), float(n), dtype=torch.float64), atol=1e-5)
    assert torch.allclose(cols[:, :n], torch.ones(2, n, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(cols[:, n], torch.full((2,), float(m), dtype=torch.float64), atol=1e-5)


def test_mutual_matches_threshold_and_mutuality() -> None:
    log_p = torch.full((1, 4, 4), -10.0)
    log_p[0, 0, 1] = math.log(0.9)  # mutual and confident
    log_p[0, 1, 0] = math.log(0.1)  # mutual but below threshold
    log_p[0, 2, 1] = math.log(0.5)  # not mutual: column 1 prefers row 0
    matches0, scores0 = mutual_matches(log_p, threshold=0.2)
    assert matches0[0].tolist() == [1, -1, -1]
    assert scores0[0, 0] == pytest.approx(0.9)


def test_matchability_is_one_minus_dustbin() -> None:
    log_p = log_optimal_transport(torch.randn(1, 6, 4), torch.tensor(0.0), 50)
    row, col = matchability(log_p)
    p = log_p.exp()
    assert torch.allclose(row[0], 1 - p[0, :6, 4], atol=1e-6)
    assert torch.allclose(col[0], 1 - p[0, 6, :4], atol=1e-6)


def test_untrained_residuals_reduce_to_descriptor_matching() -> None:
    """With zero-initialised residual branches and identity projections (the initial state),
    the matcher's assignment is Sinkhorn on plain descriptor similarities."""
    model = IMP(IMPConfig(num_blocks=3)).eval()
    data = random_inputs(30, 40)
    outputs = model(data)
    scale = model.config.descriptor_scale
    d0, d1 = data["descriptors0"] * scale, data["descriptors1"] * scale
    expected = log_optimal_transport(d0 @ d1.transpose(1, 2) / math.sqrt(128), model.assignments[0].dustbin, 10)
    for out in outputs:
        assert torch.allclose(out, expected, atol=1e-5)


def test_trained_residuals_change_the_assignment() -> None:
    model = IMP(IMPConfig(num_blocks=2)).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.05) if p.dim() > 1 else None
    data = random_inputs(30, 40)
    d0, d1 = data["descriptors0"], data["descriptors1"]
    plain = log_optimal_transport(d0 @ d1.transpose(1, 2) / math.sqrt(128), model.assignments[0].dustbin, 10)
    assert not torch.allclose(model(data)[-1], plain, atol=1e-3)


@torch.no_grad()
def test_blocks_return_attention_probabilities() -> None:
    model = IMP(IMPConfig(num_blocks=1)).eval()
    data = random_inputs(11, 17)
    x0 = model.encode(data["keypoints0"], data["scores0"], data["descriptors0"], data["size0"])
    x1 = model.encode(data["keypoints1"], data["scores1"], data["descriptors1"], data["size1"])
    y0, y1, att = model.block(0, x0, x1)
    assert y0.shape == x0.shape and y1.shape == x1.shape
    assert att.self0.shape == (1, 4, 11, 11) and att.self1.shape == (1, 4, 17, 17)
    assert att.cross0.shape == (1, 4, 11, 17) and att.cross1.shape == (1, 4, 17, 11)
    for a in (att.self0, att.self1, att.cross0, att.cross1):
        assert torch.allclose(a.sum(-1), torch.ones(a.shape[:-1]), atol=1e-5)
    score = received_attention(att.cross1)
    assert score.shape == (11,) and float(score.sum()) == pytest.approx(1.0, abs=1e-5)
    # A block can keep only a summary of its attention (what EIMP reads), or nothing.
    z0, z1, reduced = model.block(0, x0, x1, received_attention)
    assert torch.equal(z0, y0) and reduced.self0.shape == (11,) and reduced.cross0.shape == (17,)
    assert model.block(0, x0, x1, lambda p: None)[2].self0 is None


def test_model_keeps_no_state_between_calls() -> None:
    model = IMP(IMPConfig(num_blocks=2)).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.05) if p.dim() > 1 else None
    a, b = random_inputs(20, 25, seed=1), random_inputs(15, 30, seed=2)
    first = model(a)[-1]
    model(b)
    assert torch.equal(model(a)[-1], first)


def test_pooling_keeps_candidates_and_small_sets() -> None:
    torch.manual_seed(0)
    n0, n1 = 400, 300
    scores = torch.randn(1, n0, n1)
    scores[0, torch.arange(50), torch.arange(50)] = 12.0  # 50 confident matches, the rest to dustbins
    log_p = log_optimal_transport(scores, torch.tensor(4.0), 10)
    att = BlockAttention(
        torch.rand(1, 4, n0, n0).softmax(-1),
        torch.rand(1, 4, n1, n1).softmax(-1),
        torch.rand(1, 4, n0, n1).softmax(-1),
        torch.rand(1, 4, n1, n0).softmax(-1),
    )
    keep0, keep1 = adaptive_pooling(log_p, att, threshold=0.2, min_keypoints=256, candidates="matchability")
    m0, m1 = matchability(log_p)
    candidates0 = torch.nonzero(m0[0] >= 0.2).squeeze(1)
    assert set(candidates0.tolist()) <= set(keep0.tolist())
    assert len(keep0) < n0  # real pruning
    assert torch.all(keep0[1:] > keep0[:-1])  # sorted, unique indices
    # A lower threshold (uncertain pose) keeps at least as many.
    keep0_low, _ = adaptive_pooling(log_p, att, threshold=0.02, min_keypoints=256, candidates="matchability")
    assert len(keep0_low) >= len(keep0)
    # The paper's stricter candidates (best-partner probability) keep no more.
    keep0_best, _ = adaptive_pooling(log_p, att, threshold=0.2, min_keypoints=256, candidates="best_match")
    assert len(keep0_best) <= len(keep0)
    # Scores reduced inside the block give the same selection as the full probabilities.
    reduced = BlockAttention(*(received_attention(a) for a in (att.self0, att.self1, att.cross0, att.cross1)))
    assert torch.equal(adaptive_pooling(log_p, reduced, threshold=0.2, min_keypoints=256, candidates="matchability")[0], keep0)
    assert torch.equal(adaptive_pooling(log_p, reduced, threshold=0.2, min_keypoints=256)[0], keep0_best)
    # Sets of at most min_keypoints are never pruned.
    small0, small1 = adaptive_pooling(log_p, att, threshold=0.2, min_keypoints=500)
    assert len(small0) == n0 and len(small1) == n1


def test_loading_weights_does_not_import_the_compiler_stack(tmp_path) -> None:
    """`load_weights` checks a file's shapes on a network built on the meta device. An op there
    without a meta kernel of its own (nn.init.eye_ was one) makes torch import its compiler stack
    (torch._dynamo) for a decomposition: 1.7 s of every command that loads a matcher."""
    path = tmp_path / "w.pt"
    save_model(IMP(IMPConfig(num_blocks=2)), path)
    code = ("import sys, torch; before = 'torch._dynamo' in sys.modules; "
            "from impcli.models.imp import load_weights; load_weights(sys.argv[1]); "
            "print(before, 'torch._dynamo' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    before, after = done.stdout.split()
    if before == "True":
        pytest.skip("this torch imports torch._dynamo on import")
    assert after == "False"


def test_weights_roundtrip_and_clear_errors(tmp_path) -> None:
    model = IMP(IMPConfig(num_blocks=2))
    path = tmp_path / "w.pt"
    save_model(model, path, {"note": "test"})
    loaded = load_model(path)
    assert loaded.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k

    with pytest.raises(ImpError, match="not found"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ImpError, match="cannot read"):
        load_model(tmp_path / "junk.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ImpError, match="not an impcli"):
        load_model(tmp_path / "other.pt")
    blob = torch.load(path, weights_only=True)
    blob["config"]["descriptor_dim"] = 256
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(ImpError, match="does not fit"):
        load_model(tmp_path / "mismatch.pt")
