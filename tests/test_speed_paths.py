"""The fast paths (issue 24) against the reference they replace: same numbers, same matches.

Speed itself is measured (docs/performance.md), never asserted; what is asserted here is that each
fast path computes what its reference computes, that it steps aside where it cannot, and that
the choices of threads and precision follow their rules.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch

from impcli import ImpError, Matcher
from impcli import allocator, devices
from impcli.evaluation.benchmark import top_n
from impcli.models import sinkhorn as sk
from impcli.models.imp import (IMP, IMPConfig, KeyScores, _softmax_in_place, aligned, fused_key_scores,
                               fused_key_scores_pay, load_model, save_model)
from impcli.models.pooling import received_attention
from impcli.models.sinkhorn import (column_argmax, log_optimal_transport, log_sinkhorn, mutual_matches,
                                    scaling_sinkhorn, sinkhorn)
from impcli.models.workspace import Workspace
from impcli.pipeline.options import MatcherOptions

from test_model import random_inputs


def couplings_of(scores: torch.Tensor, dustbin: float) -> torch.Tensor:
    b, m, n = scores.shape
    z = torch.tensor(dustbin, dtype=scores.dtype)
    return torch.cat([torch.cat([scores, z.expand(b, m, 1)], -1), torch.cat([z.expand(b, 1, n), z.expand(b, 1, 1)], -1)], 1)


def realistic_scores(m: int, n: int, matches: int, seed: int = 0) -> torch.Tensor:
    """Scores shaped like the trained network's at 2k keypoints: most pairs in [-18, 5], a few
    true matches near 15-20 (the range measured on the example pair, block by block)."""
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(1, m, n, generator=g) * 4 - 6
    rows, cols = torch.randperm(m, generator=g)[:matches], torch.randperm(n, generator=g)[:matches]
    scores[0, rows, cols] = 15 + 5 * torch.rand(matches, generator=g)
    return scores


@torch.no_grad()
@pytest.mark.parametrize("m, n, dustbin", [(700, 500, 1.1), (300, 300, -2.0), (64, 900, 4.0)])
def test_scaling_sinkhorn_matches_the_log_domain(m: int, n: int, dustbin: float) -> None:
    c = couplings_of(realistic_scores(m, n, matches=min(m, n) // 3), dustbin)
    truth = log_sinkhorn(c.double(), 10)
    fast, reference = scaling_sinkhorn(c, 10), log_sinkhorn(c, 10)
    assert fast is not None and fast.dtype == torch.float32
    significant = truth > -20  # probabilities above 2e-9; below, both are float32 noise
    # Against the float64 truth, dustbins included: the fast form (float64 sums) within 5e-6,
    # closer than the float32 log-domain reference itself (about 1e-5).
    assert float((fast.double() - truth)[significant].abs().max()) < 5e-6
    assert float((reference.double() - truth)[significant].abs().max()) < 2e-5
    assert float((fast - reference)[significant].abs().max()) < 2e-5
    # The same matches come out.
    assert torch.equal(mutual_matches(fast, 0.2)[0], mutual_matches(reference, 0.2)[0])
    # The matcher's kernel (float32 sums, pipeline.iterative.SINKHORN_KERNEL): within 5e-5 of the
    # truth in log probability (a few times the float32 log domain's error), the same matches.
    single = scaling_sinkhorn(c, 10, accumulate=torch.float32)
    assert single is not None and float((single.double() - truth)[significant].abs().max()) < 5e-5
    assert torch.equal(mutual_matches(single, 0.2)[0], mutual_matches(reference, 0.2)[0])


@torch.no_grad()
def test_scaling_sinkhorn_handles_batches_and_masked_entries() -> None:
    scores = torch.cat([realistic_scores(200, 150, 40, seed=s) for s in range(3)])
    c = couplings_of(scores, 1.0)
    c[:, :200, :150][torch.rand(3, 200, 150) < 0.3] = float("-inf")  # as pose-guided matching gates
    fast, reference = scaling_sinkhorn(c, 10), log_sinkhorn(c, 10)
    assert fast is not None
    assert torch.equal(torch.isinf(fast), torch.isinf(reference))
    finite = torch.isfinite(reference) & (reference > -20)
    assert float((fast - reference)[finite].abs().max()) < 2e-5


def test_sinkhorn_falls_back_where_float32_cannot_hold_the_scaling(monkeypatch) -> None:
    c = couplings_of(realistic_scores(100, 80, 20), 1.0)
    reference = log_sinkhorn(c, 10)
    with torch.no_grad():
        monkeypatch.setattr(sk, "SCALING_FLOOR", 2.0)  # no sum can stay above: always too small
        assert scaling_sinkhorn(c, 10) is None
        assert torch.equal(sinkhorn(c, 10), reference)
        monkeypatch.undo()
        nan = c.clone()
        nan[0, 3, 4] = float("nan")
        assert scaling_sinkhorn(nan, 10) is None
        # Scores spanning hundreds to thousands of logits: the rows and columns normalised by their
        # maxima keep the fast form running, and closer to the float64 truth than the float32
        # log domain, whose rounding grows with the scores' magnitude.
        for scale in (200.0, 2000.0):
            wide = couplings_of(torch.randn(1, 60, 50, generator=torch.Generator().manual_seed(3)) * scale, 0.0)
            truth = log_sinkhorn(wide.double(), 10)
            significant = truth > -20
            fast = scaling_sinkhorn(wide, 10)
            assert fast is not None
            error_fast = (fast.double() - truth)[significant].abs().max()
            error_log = (log_sinkhorn(wide, 10).double() - truth)[significant].abs().max()
            assert error_fast < error_log


def test_training_keeps_the_differentiable_log_domain() -> None:
    scores = realistic_scores(40, 30, 10).requires_grad_()
    dustbin = torch.tensor(1.0, requires_grad=True)
    log_optimal_transport(scores, dustbin, 10).sum().backward()
    grad_fast = scores.grad.clone()
    scores.grad = None
    dustbin.grad = None
    log_optimal_transport(scores, dustbin, 10, fast=False).sum().backward()
    assert torch.equal(grad_fast, scores.grad)


def test_column_argmax_is_max_over_rows_with_ties() -> None:
    g = torch.Generator().manual_seed(0)
    for x in (torch.randn(2, 37, 23, generator=g), torch.randint(0, 3, (3, 40, 30), generator=g).float()):
        assert torch.equal(column_argmax(x), x.max(1).indices)
    # A view of a bordered matrix, as mutual_matches reads it.
    full = torch.randn(1, 51, 41, generator=g)
    assert torch.equal(column_argmax(full[:, :-1, :-1]), full[:, :-1, :-1].max(1).indices)


def test_mutual_matches_stay_one_to_one_with_duplicate_rows() -> None:
    scores = realistic_scores(50, 40, 20)
    scores[0, 7] = scores[0, 3]  # a duplicated keypoint: its row ties with row 3 everywhere
    log_p = log_optimal_transport(scores, torch.tensor(1.0), 10)
    matches0, _ = mutual_matches(log_p, 0.0)
    taken = matches0[0][matches0[0] >= 0]
    assert len(taken) == len(set(taken.tolist()))
    assert not (matches0[0, 3] >= 0 and matches0[0, 7] >= 0)


def test_in_place_softmax_is_softmax() -> None:
    x = torch.randn(2, 4, 33, 65) * 10
    assert torch.allclose(_softmax_in_place(x.clone()), x.softmax(-1), atol=1e-7)


def one_block_inputs(seed: int, n: int, m: int) -> tuple[IMP, torch.Tensor, torch.Tensor]:
    """A one-block network with random (non-zero) residuals, and the encoded inputs of n and m points."""
    model = IMP(IMPConfig(num_blocks=1)).eval()
    torch.manual_seed(seed)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.05) if p.dim() > 1 else None
    data = random_inputs(n, m)
    x0 = model.encode(data["keypoints0"], data["scores0"], data["descriptors0"], data["size0"])
    x1 = model.encode(data["keypoints1"], data["scores1"], data["descriptors1"], data["size1"])
    return model, x0, x1


@torch.no_grad()
def test_formed_matrices_are_stored_in_aligned_rows_with_the_same_values() -> None:
    torch.manual_seed(0)
    model = IMP(IMPConfig())
    q, k = torch.randn(1, 4, 45, 32), torch.randn(1, 4, 61, 32)
    prob = model.blocks[0].self_attention.attention.probabilities(q, k)
    assert prob.shape == (1, 4, 45, 61) and prob.stride(2) == aligned(61) == 64  # 61 keys, rows of 64
    want = ((q / math.sqrt(32)) @ k.transpose(-1, -2)).softmax(-1)
    assert torch.allclose(prob, want, rtol=1e-6, atol=1e-8)
    assert torch.allclose(received_attention(prob, fast=True), received_attention(want), rtol=1e-6)
    assignment = model.assignments[0]
    f0, f1 = torch.randn(1, 45, 128), torch.randn(1, 61, 128)
    couplings = assignment.couplings(f0, f1)
    assert couplings.shape == (1, 46, 62) and couplings.stride(1) == aligned(62) == 64
    assert torch.allclose(couplings[:, :45, :61], assignment.scores(f0, f1), rtol=1e-6, atol=1e-6)
    assert bool((couplings[:, 45, :] == assignment.dustbin).all() and (couplings[:, :, 61] == assignment.dustbin).all())


@torch.no_grad()
def test_fused_and_buffered_attention_give_the_reference_block() -> None:
    model, x0, x1 = one_block_inputs(0, 90, 70)
    ref0, ref1, ref_att = model.block(0, x0, x1, fast=False)
    fused0, fused1, fused_att = model.block(0, x0, x1, None)  # probabilities never formed
    assert fused_att.self0 is None and fused_att.cross1 is None
    assert torch.allclose(fused0, ref0, atol=1e-5) and torch.allclose(fused1, ref1, atol=1e-5)
    workspace = Workspace()
    scores = model.block(0, x0, x1, lambda p: received_attention(p, fast=True), workspace=workspace)
    assert torch.allclose(scores[0], ref0, atol=1e-5)
    for got, want in zip((scores[2].self0, scores[2].self1, scores[2].cross0, scores[2].cross1),
                         (ref_att.self0, ref_att.self1, ref_att.cross0, ref_att.cross1)):
        assert torch.allclose(got, received_attention(want), rtol=1e-5, atol=1e-9)
    # A smaller request reuses the same memory, in any dtype: views, never a reallocation.
    first = workspace.take("attention0", (1, 4, 90, 90), torch.float32, x0.device).data_ptr()
    assert workspace.take("attention0", (1, 4, 60, 50), torch.float32, x0.device).data_ptr() == first
    assert workspace.take("attention0", (1, 30, 50), torch.float64, x0.device).data_ptr() == first
    # Each slot holds its largest matrix: image 0's self (90 x 90), image 1's cross (70 x 90), 4 heads,
    # in rows padded to 96 entries (`aligned`).
    assert aligned(90) == 96 and aligned(96) == 96
    assert workspace.nbytes() == 4 * 4 * (90 * 96 + 70 * 96)
    # The probabilities themselves are still there for whoever asks.
    assert ref_att.self0.shape == (1, 4, 90, 90)
    assert torch.allclose(model.block(0, x0, x1)[2].cross0, ref_att.cross0, atol=1e-6)


def test_fast_is_a_setting_not_part_of_the_weights(tmp_path) -> None:
    model = IMP(IMPConfig(num_blocks=2))
    assert "fast" not in model.config.to_dict()
    save_model(model, tmp_path / "w.pt")
    loaded = load_model(tmp_path / "w.pt")
    assert loaded.config.fast is True and list(loaded.state_dict()) == list(model.state_dict())
    with pytest.raises(ImpError, match="fast must be true or false"):
        IMPConfig.from_dict({**model.config.to_dict(), "fast": "yes"})


def test_shipped_weights_load_unchanged() -> None:
    from impcli.pipeline.matcher import find_matcher_weights

    path = find_matcher_weights("rootsift")
    blob = torch.load(path, weights_only=True)
    model = load_model(path)
    assert model.config.to_dict() == blob["config"]
    for name, tensor in blob["state_dict"].items():
        assert torch.equal(model.state_dict()[name], tensor), name


@pytest.fixture(scope="module")
def example_pair_features(herzjesu):
    """RootSIFT features of the 640 px example pair, enough keypoints for EIMP to prune."""
    matcher = Matcher(max_keypoints=1024, resize=None, threads=1)
    return matcher.extract(herzjesu[0]), matcher.extract(herzjesu[1])


@pytest.mark.parametrize("mode", ["imp", "eimp"])
def test_fast_and_reference_kernels_give_the_same_matches(mode: str, example_pair_features) -> None:
    f0, f1 = example_pair_features
    results = {kernels: Matcher(mode=mode, resize=None, threads=1, kernels=kernels).match_features(f0, f1)
               for kernels in ("reference", "fast")}
    fast, reference = results["fast"], results["reference"]
    assert np.array_equal(fast.matches, reference.matches)
    assert np.allclose(fast.scores, reference.scores, atol=1e-4)
    assert [it.keypoints0 for it in fast.blocks] == [it.keypoints0 for it in reference.blocks]
    assert fast.config["kernels"] == "fast" and reference.config["kernels"] == "reference"


def test_bf16_runs_and_is_recorded(example_pair_features) -> None:
    f0, f1 = (top_n(f, 256) for f in example_pair_features)
    fp32 = Matcher(resize=None, threads=1, precision="fp32").match_features(f0, f1)
    bf16 = Matcher(resize=None, threads=1, precision="bf16").match_features(f0, f1)
    assert fp32.config["precision_used"] == "fp32" and bf16.config["precision_used"] == "bf16"
    same = set(map(tuple, fp32.matches)) & set(map(tuple, bf16.matches))
    assert len(same) >= 0.9 * len(fp32.matches) > 0
    with pytest.raises(ImpError, match="unknown precision"):
        MatcherOptions(precision="fp16")


# --- threads and precision rules -------------------------------------------------------------------


def test_default_threads(monkeypatch) -> None:
    for name in devices.THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert devices.default_threads(cpus=2, busy=0, torch_default=2) == 2
    assert devices.default_threads(cpus=2, busy=1, torch_default=2) == 1
    assert devices.default_threads(cpus=2, busy=7, torch_default=2) == 1  # never below one
    assert devices.default_threads(cpus=16, busy=2, torch_default=8) == 6  # physical cores cap
    assert devices.default_threads(cpus=4, busy=0, torch_default=8) == 4  # affinity mask cap
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert devices.default_threads(cpus=2, busy=0, torch_default=2) is None  # the user chose
    assert 1 <= devices.usable_cpus() and devices.busy_cpus() >= 0


def test_busy_cpus_trust_the_load_average_only_while_the_load_is_there() -> None:
    # A job still running beside us: load 1.9, two tasks running (it and this process).
    assert devices.busy_cpus("1.90 1.50 0.80 2/311 4242\n") == 1
    # A job that just ended: the average still says 2, but only this process runs.
    assert devices.busy_cpus("2.10 1.80 0.90 1/305 4243\n") == 0
    # Four busy threads elsewhere on a quiet-looking average (it has not caught up yet): the
    # average decides, as before, so a newly started job is not overcounted.
    assert devices.busy_cpus("0.40 0.10 0.00 5/320 4244\n") == 0
    assert devices.busy_cpus("3.20 2.00 1.00 5/320 4245\n") == 3
    assert devices.busy_cpus("not a loadavg") >= 0  # unreadable: the plain load average, or 0


def test_the_measured_default_is_kept_for_the_process(monkeypatch) -> None:
    for name in devices.THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(devices, "_chosen", [])
    monkeypatch.setattr(devices, "usable_cpus", lambda: 2)
    monkeypatch.setattr(devices, "_TORCH_THREADS", 2)
    monkeypatch.setattr(devices, "busy_cpus", lambda: 0)
    assert devices.default_threads() == 2
    monkeypatch.setattr(devices, "busy_cpus", lambda: 1)  # e.g. this process's own work since
    assert devices.default_threads() == 2


def test_explicit_threads_reach_torch() -> None:
    before = torch.get_num_threads()
    try:
        assert devices.set_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_threads_above_the_cpu_count_are_clamped_with_a_warning(monkeypatch) -> None:
    from impcli.errors import ImpWarning

    assert devices.clamp_threads(2, cpus=2) == 2
    with pytest.warns(ImpWarning, match="--threads 999 is more than the 2 CPUs"):
        assert devices.clamp_threads(999, cpus=2) == 2
    monkeypatch.setattr(devices, "usable_cpus", lambda: 1)
    before = torch.get_num_threads()
    try:
        with pytest.warns(ImpWarning):
            assert devices.set_threads(64) == 1
    finally:
        torch.set_num_threads(before)


def test_the_cli_prints_the_threads_warning_as_one_line(tmp_path) -> None:
    from pathlib import Path

    examples = Path(__file__).parent / "data"
    run = subprocess.run([sys.executable, "-m", "impcli", "match", str(examples / "herzjesu_0.jpg"),
                          str(examples / "herzjesu_1.jpg"), "--max-keypoints", "64", "--resize", "320",
                          "--threads", "999", "--quiet", "--out", str(tmp_path / "r.json")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    warning = [line for line in run.stderr.splitlines() if "--threads" in line]
    assert warning == [f"Warning: --threads 999 is more than the {devices.usable_cpus()} CPUs this process may "
                       f"use; using {devices.usable_cpus()}"] or devices.usable_cpus() >= 999
    assert "Traceback" not in run.stderr and (tmp_path / "r.json").is_file()


FAULTS_SCRIPT = """
import resource, sys, numpy as np
from impcli.allocator import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
first = np.ones(25_000_000)  # 200 MB: above glibc's threshold for a fresh mapping
del first
before = faults()
second = np.ones(25_000_000)
print(faults() - before)
"""


def faults_in_fresh_process(script: str, *args: str) -> int:
    """The page-fault count a script prints, run in a new Python process on glibc's own malloc
    settings (none of the MALLOC_ variables `keep_freed_memory` passes on, no GLIBC_TUNABLES)."""
    env = {name: value for name, value in os.environ.items() if name not in allocator.MALLOC_VARIABLES}
    env.pop("GLIBC_TUNABLES", None)
    out = subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_kept_memory_is_reused_without_page_faults() -> None:
    """A freed 200 MB block comes back for the next one instead of fresh pages, each faulted in."""
    default, kept = faults_in_fresh_process(FAULTS_SCRIPT, "default"), faults_in_fresh_process(FAULTS_SCRIPT, "keep")
    assert default >= 50 and kept * 10 < default


HUGE_PAGES_SCRIPT = """
import resource, sys, torch
from impcli.models import workspace
if sys.argv[1] == "plain":
    workspace.advise_huge_pages = lambda address, length: False
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
workspace.Workspace().take("attention0", (16 * 2**20,), torch.float32, torch.device("cpu")).fill_(1.0)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def transparent_huge_pages() -> str | None:
    """The kernel's transparent huge page mode (always, madvise, never), or None off Linux."""
    try:
        text = open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return None
    return text.split("[", 1)[1].split("]", 1)[0] if "[" in text else None


@pytest.mark.skipif(transparent_huge_pages() not in ("always", "madvise"), reason="no transparent huge pages")
def test_workspace_memory_is_faulted_in_huge_pages() -> None:
    """A new 64 MB slot, filled: about 16,400 page faults without the advice, about 600 with it."""
    advised = faults_in_fresh_process(HUGE_PAGES_SCRIPT, "advised")  # glibc's defaults: a fresh mapping
    assert advised < 1000
    if transparent_huge_pages() == "madvise":  # with "always" every large mapping gets them anyway
        assert faults_in_fresh_process(HUGE_PAGES_SCRIPT, "plain") > 10 * advised


def test_huge_page_advice_covers_whole_huge_pages_only(monkeypatch) -> None:
    huge = allocator.HUGE_PAGE
    assert allocator.advise_huge_pages(huge + 4096, huge) is False  # no whole huge page inside
    if platform.system() == "Linux":
        buffer = torch.empty(3 * huge, dtype=torch.uint8)
        assert allocator.advise_huge_pages(buffer.data_ptr(), buffer.numel()) is True
    monkeypatch.setattr(allocator.platform, "system", lambda: "Darwin")
    assert allocator.advise_huge_pages(0, 4 * huge) is False


FIRST_MATCH_FAULTS_SCRIPT = """
import ctypes, resource, sys
from impcli import Matcher, allocator
assert allocator.keep_freed_memory()
if sys.argv[1] == "arena-per-thread":
    ctypes.CDLL(None).mallopt(allocator.M_ARENA_MAX, 8)  # glibc's default for 2 cores
matcher = Matcher(mode="eimp", max_keypoints=1024, resize=640, threads=2)
f0, f1 = matcher.extract_pair(sys.argv[2], sys.argv[3])  # in two threads, side by side
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
matcher.match_features(f0, f1)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_the_first_match_reuses_what_the_extraction_threads_freed(herzjesu) -> None:
    """One arena: the memory the extraction threads freed serves the matcher in the main thread
    (measured on the AMD machine: about 400 new pages against 5,900-6,500 with an arena per thread)."""
    images = [str(path) for path in herzjesu]
    shared = faults_in_fresh_process(FIRST_MATCH_FAULTS_SCRIPT, "one-arena", *images)
    separate = faults_in_fresh_process(FIRST_MATCH_FAULTS_SCRIPT, "arena-per-thread", *images)
    assert shared * 5 < separate


def test_keep_freed_memory_passes_the_setting_on_and_respects_the_users() -> None:
    if platform.libc_ver()[0] == "glibc":
        environ: dict[str, str] = {"HOME": "/x"}
        assert allocator.keep_freed_memory(environ) is True
        assert environ == {"HOME": "/x", **allocator.MALLOC_VARIABLES}  # for worker processes
    for chosen in ({"MALLOC_TRIM_THRESHOLD_": "131072"}, {"GLIBC_TUNABLES": "glibc.malloc.mmap_max=4"}):
        environ = dict(chosen)
        assert allocator.keep_freed_memory(environ) is False and environ == chosen


def test_every_command_keeps_freed_memory(monkeypatch) -> None:
    from click.testing import CliRunner

    from impcli.cli import main

    calls: list[bool] = []
    monkeypatch.setattr(main, "keep_freed_memory", lambda: calls.append(True) or True)
    result = CliRunner().invoke(main.cli, ["compare", "--help"])
    assert result.exit_code == 0 and calls == [True]


def test_precision_rules(monkeypatch) -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert devices.resolve_precision("fp32", cpu) == torch.float32
    assert devices.resolve_precision("bf16", cpu) == torch.bfloat16  # asked for: runs, emulated if need be
    monkeypatch.setattr(devices, "cpu_has_fast_bf16", lambda: False)
    assert devices.resolve_precision("auto", cpu) == torch.float32  # emulated bf16 is slower: not chosen
    monkeypatch.setattr(devices, "cpu_has_fast_bf16", lambda: True)
    assert devices.resolve_precision("auto", cpu) == torch.bfloat16
    assert devices.resolve_precision("auto", cuda) == torch.float32  # untested on a GPU
    assert devices.resolve_precision(None, cpu) == torch.float32  # the default until bf16 is evaluated
    with pytest.raises(ImpError, match="unknown precision"):
        devices.resolve_precision("fp16", cpu)


def test_bf16_detection_reads_the_cpu_flags_without_torch_probes(monkeypatch) -> None:
    for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        monkeypatch.delattr(torch.cpu, name, raising=False)
    monkeypatch.setattr(devices, "_cpu_flags", lambda: {"avx512f", "amx_bf16"})
    assert devices.cpu_has_fast_bf16()
    monkeypatch.setattr(devices, "_cpu_flags", lambda: {"avx512f", "avx512bw"})
    assert not devices.cpu_has_fast_bf16()


# --- the benchmark with both paths -------------------------------------------------------------------


def test_benchmark_times_both_kernels_interleaved(herzjesu, random_weights) -> None:
    from impcli.evaluation.benchmark import run_benchmark

    report = run_benchmark(*herzjesu, keypoints=[128], modes=["imp", "eimp"], runs=2, threads=1,
                           weights=random_weights, extractors=[], kernels=["fast", "reference"])
    assert [(r.mode, r.kernels) for r in report.rows] == [("imp", "fast"), ("imp", "reference"),
                                                          ("eimp", "fast"), ("eimp", "reference")]
    assert all(len(r.runs_s) == 2 and r.cpu_s > 0 for r in report.rows)
    assert report.speedup("imp", 128) > 0 and report.speedup("imp-all", 128) is None
    assert report.row("imp", 128, "fast").matches == report.row("imp", 128, "reference").matches
    assert report.precision == "fp32" or cpu_bf16()
    with pytest.raises(ImpError, match="unknown kernels"):
        run_benchmark(*herzjesu, keypoints=[64], modes=["imp"], runs=1, threads=1, weights=random_weights,
                      extractors=[], kernels=["quick"])


def cpu_bf16() -> bool:
    return devices.cpu_has_fast_bf16()


def test_bench_command_shows_the_speed_up(herzjesu, random_weights) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    result = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs",
                                      "1", "--threads", "1", "--weights", str(random_weights), "--extractors", "none",
                                      "--kernels", "fast,reference", "--precision", "fp32"])
    assert result.exit_code == 0, result.output
    assert "speed-up" in result.output and "reference" in result.output and "fp32" in result.output


@torch.no_grad()
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("n, m", [(130, 77), (64, 200)])  # sizes off and on the bf16 padding bucket
def test_fused_key_scores_equal_the_reduced_probabilities(dtype: torch.dtype, n: int, m: int) -> None:
    g = torch.Generator().manual_seed(n + m)
    # Rounded to `dtype` first, so that the reference (float32) sees the kernel's inputs.
    q, k, v = (torch.randn(1, 4, size, 64, generator=g).mul(2).to(dtype) for size in (n, m, m))
    out, scores = fused_key_scores(q, k, v)
    q, k, v = q.float(), k.float(), v.float()
    prob = ((q / 8) @ k.transpose(-1, -2)).softmax(-1)
    want = received_attention(prob)
    assert scores.shape == (m,) and scores.dtype == torch.float32
    assert abs(float(scores.sum()) - 1) < 1e-5
    # float32: the same sums to rounding; bfloat16: within its 8-bit mantissa, measured ~4e-3.
    tolerance = 1e-5 if dtype == torch.float32 else 2e-2
    assert float((scores - want).abs().max() / want.max()) < tolerance
    assert float((out.float() - prob @ v).abs().max()) < (1e-5 if dtype == torch.float32 else 3e-2)


@torch.no_grad()
def test_a_bf16_block_asked_for_key_scores_never_forms_the_matrices() -> None:
    model, x0, x1 = one_block_inputs(1, 150, 97)
    ref0, ref1, ref = model.block(0, x0, x1, received_attention)  # float32, matrices formed
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert fused_key_scores_pay(x0.bfloat16())
        y0, y1, got = model.block(0, x0, x1, KeyScores(fast=True))
    for a, b in ((got.self0, ref.self0), (got.self1, ref.self1), (got.cross0, ref.cross0), (got.cross1, ref.cross1)):
        assert a.dim() == 1 and a.shape == b.shape
        assert float((a - b).abs().max() / b.max()) < 2e-2
    assert float((y0.float() - ref0).abs().max() / ref0.abs().max()) < 3e-2
    assert not fused_key_scores_pay(x0)  # float32 forms the matrices (quicker there)


def test_benchmark_times_several_precisions_against_the_float32_reference(herzjesu, random_weights) -> None:
    from impcli.evaluation.benchmark import run_benchmark

    report = run_benchmark(*herzjesu, keypoints=[96], modes=["imp"], runs=1, threads=1, weights=random_weights,
                           extractors=[], kernels=["fast", "reference"], precision=["fp32", "bf16"])
    # The reference kernels are timed in float32 only: they are the path the others replace.
    assert [(r.kernels, r.precision) for r in report.rows] == [("fast", "fp32"), ("fast", "bf16"),
                                                               ("reference", "fp32")]
    assert report.precision == "fp32,bf16"
    for name in ("fp32", "bf16"):
        fast, reference = report.row("imp", 96, "fast", name), report.row("imp", 96, "reference", "fp32")
        assert report.speedup("imp", 96, name) == pytest.approx(reference.median_s / fast.median_s)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_bench_on_cuda_without_a_gpu_says_so(herzjesu, random_weights) -> None:
    from click.testing import CliRunner

    from impcli.cli.main import cli

    result = CliRunner().invoke(cli, ["bench", *map(str, herzjesu), "--keypoints", "64", "--modes", "imp", "--runs",
                                      "1", "--weights", str(random_weights), "--extractors", "none", "--device", "cuda"])
    assert result.exit_code == 1
    assert "cuda" in result.output.lower() and "Traceback" not in result.output


def test_the_products_tool_times_each_size_with_and_without_padding(capsys) -> None:
    from conftest import load_tool

    tool = load_tool("time_products")
    calls: list[str] = []
    times = tool.median_ms({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, runs=3)
    assert calls == ["a", "b"] + ["a", "b"] * 3 and set(times) == {"a", "b"}  # a warm-up, then interleaved
    assert tool.main(["--runs", "1", "--threads", "1"]) == 0
    *rows, fresh = capsys.readouterr().out.strip().splitlines()[1:]
    assert [row.split()[:3] for row in rows] == [["1694", "x", "1694"], ["1712", "x", "1712"], ["1694", "x", "1602"],
                                                 ["1370", "x", "1207"], ["2048", "x", "2048"]]
    assert all(row.count(" ms") == 3 for row in rows)
    assert fresh.startswith("2048 x 2048 q k^T into fresh memory:") and fresh.count(" ms") == 2
