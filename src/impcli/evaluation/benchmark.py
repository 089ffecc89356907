"""Speed and memory of the matcher alone, IMP against EIMP, at growing keypoint counts; and
the time each feature type takes to extract.

Everything runs in one process, on the same features: the pair's keypoints are extracted
once (timed separately) at the largest count and the top-N by score are used for each N.
Each configuration (mode; kernels: the fast path or the reference it replaced; precision of the
network blocks) is warmed up,
then the timed runs go round all configurations of a keypoint count in turn (A, B, A, B, ...),
so that a machine whose speed drifts (other jobs starting and stopping) slows every
configuration alike and the ratios between them stay fair. Peak memory is the process's
resident set size sampled during a configuration's runs (it includes what earlier
configurations left allocated).
Extraction is timed per feature type on the pair at the matching commands' working size.
"""

from __future__ import annotations

import os
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..features.base import Features

#: name -> Matcher options. "imp-all" is the reference: every block, no early stop. "lg-*": the same
#: procedures on LightGlue's network (`--features aliked`).
MODES: dict[str, dict] = {
    "imp-all": {"mode": "imp", "early_stop": False},
    "imp": {"mode": "imp"},
    "eimp": {"mode": "eimp"},
    "eimp-matchability": {"mode": "eimp", "pool_candidates": "matchability"},
    "lg-imp": {"network": "lightglue", "mode": "imp"},
    "lg-eimp": {"network": "lightglue", "mode": "eimp"},
}

#: name -> LightGlue's own procedure (`LightGlue.match_adaptive` arguments) on our LightGlue network:
#: its defaults (confidence exit 0.95, pruning 0.99), and all 9 layers on every keypoint.
LIGHTGLUE_OWN: dict[str, dict] = {
    "lightglue": {},
    "lightglue-all": {"depth_confidence": -1, "width_confidence": -1},
}


@dataclass
class _OwnResult:
    """What the benchmark reads of a match, for LightGlue's own procedure."""

    timing: dict
    blocks: list
    num_matches: int

    @property
    def blocks_run(self) -> int:
        return len(self.blocks)


class LightGlueOwnMatcher:
    """LightGlue's own procedure timed as a Matcher is: its matches, then the same final geometry
    (`pipeline.geometry.final_geometry`; F without intrinsics), on the Matcher's network and device."""

    def __init__(self, matcher, arguments: dict):
        self.matcher, self.arguments = matcher, arguments
        self.extractor, self.device, self.precision = matcher.extractor, matcher.device, matcher.precision

    def match_features(self, f0: Features, f1: Features) -> _OwnResult:
        import torch

        from ..pipeline.geometry import final_geometry
        from ..pipeline.trace import BlockEntry

        start = time.perf_counter()
        tensors = []
        for f in (f0, f1):
            tensors += [torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None].to(self.device),
                        torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(self.device),
                        torch.tensor([f.image_size], dtype=torch.float32, device=self.device)]
        found = self.matcher.model.match_adaptive(*tensors, **self.arguments)
        pairs = found.pairs.cpu().numpy()
        final_geometry(f0.keypoints[pairs[:, 0]], f1.keypoints[pairs[:, 1]], f0.image_size, f1.image_size, None, None,
                       self.matcher.options)
        blocks = [BlockEntry(t + 1, len(f0), len(f1)) for t in range(found.layers - 1)]
        blocks.append(BlockEntry(found.layers, found.kept0, found.kept1))
        return _OwnResult({"match_s": time.perf_counter() - start}, blocks, len(pairs))


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Samples the resident set size in a thread; `peak` is the largest value seen."""

    def __init__(self, interval_s: float = 0.002):
        self.interval = interval_s
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.interval)

    def __enter__(self) -> "PeakMemory":
        self.peak = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


#: Kernel paths a benchmark can time: the fast one, and the reference it is checked against.
KERNELS = ("fast", "reference")


@dataclass
class BenchRow:
    mode: str
    keypoints: int
    median_s: float
    runs_s: list[float]
    blocks: float  # blocks run (mean over runs)
    peak_rss_gb: float
    kept_last_block: tuple[int, int]  # keypoints in each image in the last block run
    matches: int
    kernels: str = "fast"
    cpu_s: float = 0.0  # median process CPU time per run (all threads together)
    precision: str = "fp32"  # what the network blocks ran in


@dataclass
class ExtractionRow:
    """One feature type's extraction time per image (median over both images and all runs)."""

    features: str
    image_size: tuple[int, int]  # (width, height) the extractor saw, of the first image
    max_keypoints: int | None  # the budget; None: no limit
    keypoints: float  # mean over the two images
    median_s: float
    runs_s: list[float]


@dataclass
class BenchReport:
    threads: int
    extract_s: float
    image_size: tuple[int, int]
    rows: list[BenchRow] = field(default_factory=list)
    machine: str = ""
    extraction: list[ExtractionRow] = field(default_factory=list)
    #: feature type -> why its extraction was not timed (its weights were not found)
    extraction_skipped: dict[str, str] = field(default_factory=dict)
    precision: str = "fp32"  # what the network blocks ran in (comma-separated when several were timed)
    load_before: float = 0.0  # 1-minute load average when the benchmark started

    def to_dict(self) -> dict:
        return asdict(self)

    def row(self, mode: str, keypoints: int, kernels: str = "fast", precision: str | None = None) -> BenchRow | None:
        """The row of a configuration; precision None: the first timed."""
        return next((r for r in self.rows if (r.mode, r.keypoints, r.kernels) == (mode, keypoints, kernels)
                     and precision in (None, r.precision)), None)

    def ratio(self, mode: str, keypoints: int, reference: str = "imp-all", kernels: str = "fast",
              precision: str | None = None) -> float | None:
        """Time of `mode` over the time of `reference`, both with `kernels` and `precision`."""
        a, b = self.row(mode, keypoints, kernels, precision), self.row(reference, keypoints, kernels, precision)
        return a.median_s / b.median_s if a and b and b.median_s > 0 else None

    def speedup(self, mode: str, keypoints: int, precision: str = "fp32") -> float | None:
        """The float32 reference kernels' time (the path the fast ones replaced) over the fast
        kernels' time in `precision`, same mode and count."""
        fast = self.row(mode, keypoints, "fast", precision)
        reference = self.row(mode, keypoints, "reference", "fp32")
        return reference.median_s / fast.median_s if fast and reference and fast.median_s > 0 else None


def top_n(features: Features, n: int) -> Features:
    """The n best-scoring keypoints (extractors return them sorted by score)."""
    order = np.argsort(-features.scores, kind="stable")[:n]
    return features.subset(np.sort(order))


def machine_description() -> str:
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs"


def device_description(device) -> str:
    """The GPU's name for a CUDA device, else the CPU's (`machine_description`)."""
    import torch

    if getattr(device, "type", str(device)) == "cuda":
        return torch.cuda.get_device_name(device)
    return machine_description()


def load_extractors(names: list[str] | None, max_keypoints: int = 2048) -> tuple[dict, dict[str, str]]:
    """The extractors to time, by name, and {name: why not} for those left out.

    `names` None means every registered type, leaving out those whose weights are not found;
    a type named explicitly must be available (ImpError otherwise).
    """
    from ..errors import ImpError
    from ..features import EXTRACTORS, get_extractor

    extractors, skipped = {}, {}
    for name in list(EXTRACTORS) if names is None else [n.strip().lower() for n in names]:
        try:
            extractors[name] = get_extractor(name, max_keypoints=max_keypoints)
        except ImpError as error:
            if names is not None:
                raise
            skipped[name] = str(error)
    return extractors, skipped


def time_extraction(image0, image1, extractors: dict, resize: int | None = 1024, runs: int = 3) -> list[ExtractionRow]:
    """Time each extractor's `extract` on both images (`runs` times each, after a warm-up).

    The images are loaded once, at `resize` as the matching commands do, so that only
    extraction is timed.
    """
    from ..io.images import load_image

    images = [load_image(image0, resize=resize), load_image(image1, resize=resize)]
    rows = []
    for name, extractor in extractors.items():
        counts = [len(extractor.extract(image)) for image in images]  # warm-up
        times = []
        for _ in range(runs):
            for image in images:
                start = time.perf_counter()
                extractor.extract(image)
                times.append(time.perf_counter() - start)
        budget = getattr(extractor, "max_keypoints", None)
        rows.append(ExtractionRow(name, images[0].size, budget, float(np.mean(counts)), statistics.median(times),
                                  times))
    return rows


def run_benchmark(
    image0,
    image1,
    keypoints: list[int],
    modes: list[str],
    runs: int = 3,
    threads: int | None = None,
    weights: str | os.PathLike | None = None,
    upscale: float = 1.0,
    progress: Callable[[str], None] | None = None,
    extractors: list[str] | None = None,
    extract_resize: int | None = 1024,
    extract_keypoints: int = 2048,
    kernels: list[str] | None = None,
    precision: str | list[str] | None = None,
    device: str = "cpu",
    features: str = "rootsift",
) -> BenchReport:
    """Time Matcher.match_features per mode, kernels and keypoint count (median of `runs` after a
    warm-up, the runs interleaved across configurations), then each feature type's extraction
    (`load_extractors`, `time_extraction`; [] times none).

    kernels: any of KERNELS (default: the fast path only); precision: MatcherOptions.precision,
    or a list of them, each timed (the reference kernels in float32 only: they are the path
    being replaced). device: MatcherOptions.device (cpu, cuda or auto). features: what every mode
    matches (the lg-* modes and LightGlue's own, `LIGHTGLUE_OWN`, need aliked).
    """
    import cv2
    import torch

    from ..devices import precision_name, set_threads
    from ..io.images import load_image
    from ..pipeline.matcher import Matcher

    if threads:
        set_threads(threads)
    threads = torch.get_num_threads()
    from ..errors import ImpError

    unknown = [m for m in modes if m not in MODES and m not in LIGHTGLUE_OWN]
    if unknown:
        raise ImpError(f"unknown benchmark modes {unknown}; known: {', '.join([*MODES, *LIGHTGLUE_OWN])}")
    kernels = list(kernels or ["fast"])
    if not kernels or any(k not in KERNELS for k in kernels):
        raise ImpError(f"unknown kernels {kernels}; known: {', '.join(KERNELS)}")
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0

    # Built first, so that a type named but not available fails before the long matcher runs.
    extracting, skipped = load_extractors(extractors, extract_keypoints) if extractors != [] else ({}, {})
    precisions = list(dict.fromkeys(precision if isinstance(precision, (list, tuple)) else [precision]))
    matchers = {}
    for m in modes:
        for k in kernels:
            for p in precisions:
                options = MODES.get(m, {"network": "lightglue"})
                matcher: Matcher | LightGlueOwnMatcher = Matcher(
                                  max_keypoints=max(keypoints), resize=None, weights=weights, threads=threads,
                                  kernels=k, precision=p, device=device, features=features, **options)
                if m in LIGHTGLUE_OWN:
                    matcher = LightGlueOwnMatcher(matcher, LIGHTGLUE_OWN[m])
                key = (m, k, precision_name(matcher.precision))
                if key not in matchers and not (k == "reference" and key[2] != "fp32" and len(precisions) > 1):
                    matchers[key] = matcher
    first = next(iter(matchers.values()))

    def load(image):
        loaded = load_image(image, resize=None)
        if upscale != 1.0:
            # More pixels, more keypoints: the largest counts need images over 1024 px.
            gray = cv2.resize(loaded.gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
            loaded = type(loaded)(gray=gray, scale=(1.0, 1.0), original_size=(gray.shape[1], gray.shape[0]))
        return loaded

    start = time.perf_counter()
    f0, f1 = first.extractor.extract(load(image0)), first.extractor.extract(load(image1))
    report = BenchReport(threads=threads, extract_s=(time.perf_counter() - start) / 2,
                         image_size=f0.image_size, machine=device_description(first.device),
                         precision=",".join(dict.fromkeys(key[2] for key in matchers)), load_before=load_before)
    for n in keypoints:
        a, b = top_n(f0, n), top_n(f1, n)
        if min(len(a), len(b)) < n:
            if progress:
                progress(f"skipping {n} keypoints: the images give only {min(len(f0), len(f1))}")
            continue
        for matcher in matchers.values():
            matcher.match_features(a, b)  # warm-up
        times: dict = {key: [] for key in matchers}
        cpu: dict = {key: [] for key in matchers}
        blocks: dict = {key: [] for key in matchers}
        peaks: dict = {key: 0 for key in matchers}
        results: dict = {}
        for _ in range(runs):
            for key, matcher in matchers.items():  # A, B, A, B: drift slows all alike
                with PeakMemory() as memory:
                    started = time.process_time()
                    results[key] = result = matcher.match_features(a, b)
                    cpu[key].append(time.process_time() - started)
                peaks[key] = max(peaks[key], memory.peak)
                times[key].append(result.timing["match_s"])
                blocks[key].append(result.blocks_run)
        for key, matcher in matchers.items():
            mode, kernel, name = key
            result = results[key]
            last = result.blocks[-1]
            row = BenchRow(mode, n, statistics.median(times[key]), times[key], float(np.mean(blocks[key])),
                           peaks[key] / 2**30, (last.keypoints0, last.keypoints1), result.num_matches,
                           kernels=kernel, cpu_s=statistics.median(cpu[key]), precision=name)
            report.rows.append(row)
            if progress:
                progress(f"{mode:8s} {kernel:9s} {name} {n:5d} kpts: {row.median_s:.3f} s, {row.blocks:.1f} blocks, "
                         f"{row.peak_rss_gb:.2f} GB")
    report.extraction = time_extraction(image0, image1, extracting, resize=extract_resize, runs=runs)
    report.extraction_skipped = skipped
    if progress:
        for timed in report.extraction:
            progress(f"{timed.features} extraction: {timed.median_s:.3f} s per image")
    return report


def default_pair() -> tuple[Path, Path]:
    """The bundled example pair (Herz-Jesu, Strecha et al.)."""
    from ..weights import weights_dir

    root = weights_dir().parent / "examples"
    return root / "herzjesu_0.jpg", root / "herzjesu_1.jpg"
