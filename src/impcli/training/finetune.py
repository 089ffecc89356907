"""Fine-tune the matcher on a photo collection of your own: no depth, no poses, no downloads.

    from impcli.training.finetune import finetune
    report = finetune("photos/facade", "facade.pt", log=print)
    report.verdict, report.message          # did it beat the starting weights on held-out pairs?

`imp finetune PHOTOS --out WEIGHTS.pt` runs the same stages:

1. **Label** each photo folder through Structure-from-Motion (`datasets.sfm.build_sfm_cache`):
   reconstruct it with our own keypoints (kept in WORK/<folder name>, so a rerun, or
   `imp data sfm --work WORK`, reuses it) and turn the tracks into labelled pairs.
2. **Split** the images, not the pairs: a part of each folder is held out (`holdout`, a
   fraction of its labelled images; a seeded, connected part, grown from a random image by
   adding the image sharing the most labelled pairs with it, so that few pairs are lost) and
   only pairs of two held-out images are held-out pairs. A pair joining a held-out and a
   training image is used for neither, so no held-out image is ever trained on.
3. **Validate the starting weights** on the held-out pairs (`training.validate`: pose AUC with
   the SfM cameras as truth, per-block precision / recall against the tracks), for each mode.
4. **Fine-tune** from the starting weights (the shipped `imp_<features>.pt`, `init`, or an
   untrained network where no weights exist for the feature type) with the trainer
   (`training.trainer.Trainer`), resumable from RUN/training; synthetic caches given as `data`
   are mixed in (`data_fraction` of the draws) against forgetting.
5. **Validate the fine-tuned weights** on the same pairs, compare pair by pair (paired
   bootstrap of the AUC@10 gap, `evaluation.paired`), write the weights (the format of
   weights/imp_rootsift.pt, with the run's provenance in their metadata) and a JSON report.

The weights are written whatever the verdict; the report and its message say whether they beat
the starting weights, and whether the gap is larger than its bootstrap interval (it rarely is on
the handful of held-out pairs a small folder gives).

RUN (default: <out stem>.finetune beside the weights) holds the labels, the split, the training
run and the validation reports (`imp eval`'s format, so `imp compare` reads them). Rerunning
the same command resumes; a rerun with other settings is refused, except --steps (more steps
continue the run).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ImpError

#: The stages a progress object is told about after each folder's reconstruction stages
#: (features, pairs, matching, database, mapping): split, before <mode>, training, after <mode>.
#: A training pair needs this many ground-truth matches (the trainer's own rule, Trainer._trainable).
MIN_TRAIN_MATCHES = 16
#: Folders with fewer labelled images than this are used for training only (nothing to hold out).
MIN_SPLIT_IMAGES = 4
#: Below this many held-out pairs no gap is called clear: a percentile bootstrap of a handful of
#: pairs (one pair: every resample is that pair) says nothing about the spread.
MIN_CLEAR_PAIRS = 10
#: What RUN/finetune.json records; a rerun must agree on all but these.
_RERUN_MAY_CHANGE = ("steps", "threads", "device", "modes", "min_train_pairs", "min_heldout_pairs")
SETTINGS_FILE = "finetune.json"
SPLIT_FILE = "split.json"


@dataclass(frozen=True)
class FinetuneConfig:
    """Every setting of a fine-tuning run, with small defaults for a CPU (minutes, not hours)."""

    # Features and the reconstruction's matcher (the labels are made with these keypoints).
    features: str = "rootsift"
    feature_weights: str | None = None
    colour: bool = False  # ALIKED: extract from the colour images
    max_keypoints: int = 1024
    resize: int | None = 640
    mode: str = "eimp"  # matcher mode of the reconstruction
    threads: int | None = None
    device: str = "auto"
    # Labelling (datasets.sfm.build_sfm_cache).
    pairs: str = "auto"  # exhaustive up to 30 images, else retrieval:15
    max_pairs: int = 400
    min_shared: int = 30
    match_px: float = 3.0
    unmatched_px: float = 8.0
    # The split.
    holdout: float = 0.3
    seed: int = 0
    min_train_pairs: int = 8
    min_heldout_pairs: int = 3
    # Training (training.trainer.TrainConfig).
    init: str | None = None  # default: the shipped imp_<features>.pt
    data: tuple[str, ...] = ()  # synthetic caches mixed in against forgetting
    data_fraction: float = 0.5  # of the draws, when data is given
    steps: int = 300
    batch_size: int = 4
    num_keypoints: int = 512
    lr: float = 5e-5
    warmup_steps: int = 30
    decay_start: float = 0.5
    crop_probability: float = 0.0
    # Validation.
    modes: tuple[str, ...] = ("imp", "eimp")

    def __post_init__(self) -> None:
        from ..features import EXTRACTORS

        object.__setattr__(self, "data", tuple(str(d) for d in self.data))
        object.__setattr__(self, "modes", tuple(self.modes))
        if self.features not in EXTRACTORS:
            raise ImpError(f"unknown feature type {self.features!r}; known: {', '.join(EXTRACTORS)}")
        if not 0.0 < self.holdout < 1.0:
            raise ImpError(f"the held-out fraction must lie between 0 and 1, got {self.holdout}")
        if not 0.0 <= self.data_fraction < 1.0:
            raise ImpError(f"the fraction of synthetic draws must lie in [0, 1), got {self.data_fraction}")
        if not self.modes or any(m not in ("imp", "eimp") for m in self.modes):
            raise ImpError(f"validation modes must be imp and / or eimp, got {', '.join(self.modes) or 'none'}")
        for name in ("steps", "batch_size", "num_keypoints", "max_pairs", "min_shared", "max_keypoints"):
            if getattr(self, name) < 1:
                raise ImpError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.min_train_pairs < 1 or self.min_heldout_pairs < 1:
            raise ImpError("at least one training and one held-out pair are needed")
        if self.lr <= 0 or self.warmup_steps < 0:
            raise ImpError("the learning rate must be positive and the warm-up not negative")


# --- the split ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairRef:
    """One labelled pair: its folder, its index in that folder's labels, its two images."""

    scene: str
    index: int
    name0: str
    name1: str


@dataclass
class Split:
    """Held-out images per folder and the pairs on each side; `dropped` pairs join the two sides."""

    heldout_images: dict[str, list[str]]
    train: list[PairRef]
    heldout: list[PairRef]
    dropped: int

    def to_dict(self) -> dict[str, Any]:
        return {"heldout_images": self.heldout_images, "train_pairs": len(self.train),
                "heldout_pairs": len(self.heldout), "dropped_pairs": self.dropped,
                "heldout": [[p.scene, p.name0, p.name1] for p in self.heldout],
                "train": [[p.scene, p.name0, p.name1] for p in self.train]}


def split_pairs(pairs: Sequence[PairRef], holdout: float, seed: int = 0, tries: int = 16) -> Split:
    """Hold out about `holdout` of each folder's images; a pair is held out when both its images are.

    The held-out images of a folder are grown from a random image, adding each time the image
    that shares the most labelled pairs with those taken (ties in a seeded order); of `tries`
    starting images, the one losing the fewest pairs to the split is kept. A folder of fewer than
    MIN_SPLIT_IMAGES images is for training only. Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    by_scene: dict[str, list[PairRef]] = {}
    for p in pairs:
        by_scene.setdefault(p.scene, []).append(p)
    heldout_images: dict[str, list[str]] = {}
    for scene in sorted(by_scene):
        scene_pairs = by_scene[scene]
        images = sorted({n for p in scene_pairs for n in (p.name0, p.name1)})
        if len(images) < MIN_SPLIT_IMAGES:
            heldout_images[scene] = []
            continue
        k = min(max(2, round(holdout * len(images))), len(images) - 2)
        links: dict[str, dict[str, int]] = {n: {} for n in images}
        for p in scene_pairs:
            links[p.name0][p.name1] = links[p.name0].get(p.name1, 0) + 1
            links[p.name1][p.name0] = links[p.name1].get(p.name0, 0) + 1
        order = [images[i] for i in rng.permutation(len(images))]
        rank = {n: r for r, n in enumerate(order)}
        best: tuple[tuple[int, int], list[str]] | None = None
        for start in order[:tries]:
            taken = {start}
            while len(taken) < k:
                taken.add(max((n for n in images if n not in taken),
                              key=lambda n: (sum(links[n].get(t, 0) for t in taken), -rank[n])))
            n_held = sum(p.name0 in taken and p.name1 in taken for p in scene_pairs)
            n_train = sum(p.name0 not in taken and p.name1 not in taken for p in scene_pairs)
            score = (n_held + n_train, n_held)
            if best is None or score > best[0]:
                best = (score, sorted(taken))
        assert best is not None
        heldout_images[scene] = best[1]
    train, held, dropped = [], [], 0
    for p in pairs:
        out = set(heldout_images.get(p.scene, ()))
        sides = (p.name0 in out, p.name1 in out)
        if all(sides):
            held.append(p)
        elif not any(sides):
            train.append(p)
        else:
            dropped += 1
    return Split(heldout_images, train, held, dropped)


# --- mixing ------------------------------------------------------------------------------------


class MixedPairs:
    """Two pair sequences read as one, `fraction` of uniform draws landing in `extra`.

    The trainer draws indices uniformly; the first (1 - fraction) of this long index range
    cycles through `primary`, the rest through `extra`, so each is drawn at its share whatever
    the sizes (a few dozen photo pairs beside thousands of synthetic ones).
    """

    LENGTH = 1 << 20

    def __init__(self, primary: Any, extra: Any, fraction: float):
        if not len(primary) or not len(extra):
            raise ImpError("nothing to mix: a set of pairs is empty")
        self.primary, self.extra = primary, extra
        self.split = int(round((1.0 - fraction) * self.LENGTH))

    def __len__(self) -> int:
        return self.LENGTH

    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += self.LENGTH
        if not 0 <= index < self.LENGTH:
            raise IndexError("pair index out of range")
        if index < self.split:
            return self.primary[index % len(self.primary)]
        return self.extra[(index - self.split) % len(self.extra)]


# --- the report --------------------------------------------------------------------------------


@dataclass
class ModeComparison:
    """One matcher mode on the held-out pairs, before and after fine-tuning."""

    mode: str
    before: dict[str, Any]  # evaluation.report's summary dict: auc, precision_per_block, ...
    after: dict[str, Any]
    auc10_change: float  # after - before, AUC@10 in [−1, 1]
    auc10_interval: tuple[float, float]  # 95% paired bootstrap interval of that change
    prob_better: float  # fraction of resamples in which the fine-tuned AUC@10 is higher

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["auc10_interval"] = list(self.auc10_interval)
        return d


@dataclass
class FinetuneReport:
    """What `finetune` did and found; `verdict` is better, worse, mixed or unchanged."""

    out: str
    json: str
    run: str
    work: str
    photos: list[str]
    init: str
    init_source: str  # shipped, given, or untrained
    scenes: list[dict[str, Any]]
    failed: dict[str, str]
    split: dict[str, Any]
    training: dict[str, Any]
    modes: list[ModeComparison]
    verdict: str
    clear: bool  # every mode's interval excludes 0 on the verdict's side, over MIN_CLEAR_PAIRS pairs or more
    message: str
    reports: dict[str, str]  # validation reports (imp eval's format), by "before_imp" etc.
    settings: dict[str, Any]
    times_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["modes"] = [m.to_dict() for m in self.modes]
        return {"impcli": __version__, **d}


def verdict(modes: Sequence[ModeComparison], pairs: int) -> tuple[str, bool]:
    """better / worse when AUC@10 moved the same way in every mode, else mixed (or unchanged);
    clear when every mode's bootstrap interval lies on that side of 0 and there are at least
    MIN_CLEAR_PAIRS held-out pairs."""
    changes = [m.auc10_change for m in modes]
    enough = pairs >= MIN_CLEAR_PAIRS
    if all(abs(c) < 1e-12 for c in changes):
        return "unchanged", False
    if all(c > 0 for c in changes):
        return "better", enough and all(m.auc10_interval[0] > 0 for m in modes)
    if all(c < 0 for c in changes):
        return "worse", enough and all(m.auc10_interval[1] < 0 for m in modes)
    return "mixed", False


def _message(verdict_: str, clear: bool, modes: Sequence[ModeComparison], heldout_pairs: int, out: Path) -> str:
    gaps = ", ".join(f"{m.mode.upper()} {100 * m.auc10_change:+.1f}" for m in modes)
    intervals = ", ".join(f"{m.mode.upper()} {100 * m.auc10_interval[0]:+.1f} to {100 * m.auc10_interval[1]:+.1f}"
                          for m in modes)
    where = f"on {heldout_pairs} held-out pair{'s' if heldout_pairs != 1 else ''}"
    if verdict_ == "better":
        head = f"the fine-tuned weights beat the starting weights {where} (AUC@10 {gaps})"
    elif verdict_ == "worse":
        head = f"the fine-tuned weights are WORSE than the starting weights {where} (AUC@10 {gaps})"
    elif verdict_ == "mixed":
        head = f"the fine-tuned weights are better in one mode and worse in another {where} (AUC@10 {gaps})"
    else:
        head = f"the fine-tuned weights match the starting weights' AUC@10 {where}"
    if verdict_ in ("better", "worse"):
        if clear:
            head += f"; the gap is beyond the noise (95% interval {intervals})"
        elif heldout_pairs < MIN_CLEAR_PAIRS:
            head += f"; too few held-out pairs to tell a gap from noise (fewer than {MIN_CLEAR_PAIRS})"
        else:
            head += f"; within the noise of so few pairs (95% interval {intervals})"
    tail = f"; written to {out}"
    if verdict_ != "better":
        tail += " anyway: keep the starting weights unless other checks favour these"
    return head + tail


# --- the run -----------------------------------------------------------------------------------


def finetune(photos: str | os.PathLike[str] | Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
             config: FinetuneConfig | None = None, *, work: str | os.PathLike[str] | None = None,
             run: str | os.PathLike[str] | None = None, json_path: str | os.PathLike[str] | None = None,
             force: bool = False, progress: Any = None, log: Callable[[str], None] | None = None,
             **changes: Any) -> FinetuneReport:
    """Reconstruct, label, split, fine-tune and validate; write `out` and its JSON report.

    `photos`: one folder or several. `config`: a FinetuneConfig, or its fields as keyword
    arguments (`steps=600`). `work`: where reconstructions are kept (WORK/<folder name>,
    imp data sfm's layout; default RUN/sfm). `run`: the run folder (default: <out stem>.finetune
    beside `out`). `json_path`: the report (default: `out` with .json). An existing `out` or
    report is an error unless `force`. `progress`: a batch.Progress (one stage after the
    other); `log`: receives one line per event (silent by default).
    """
    from ..batch import NoProgress

    try:
        cfg = replace(config or FinetuneConfig(), **changes)
    except TypeError as exc:
        raise ImpError(f"finetune: {exc}") from None
    say = log or (lambda line: None)
    progress = progress or NoProgress()
    started = time.perf_counter()
    folders = [Path(photos)] if isinstance(photos, (str, os.PathLike)) else [Path(p) for p in photos]
    out = Path(out)
    json_file = Path(json_path) if json_path else out.with_suffix(".json")
    run_dir = Path(run) if run else out.with_name(out.stem + ".finetune")
    work_dir = Path(work) if work else run_dir / "sfm"
    names = _check_inputs(folders, out, json_file, force, cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    init, init_source = _initial_weights(cfg, run_dir, say)
    _check_settings(run_dir, {"photos": [str(f.resolve()) for f in folders], "init": str(init),
                              **{k: v for k, v in asdict(cfg).items() if k not in _RERUN_MAY_CHANGE
                                 # recorded only when on, so runs made before the option still resume
                                 and not (k == "colour" and not v)}})
    times: dict[str, float] = {}

    # 1. Reconstruct and label each folder.
    scenes, failed, labelled = _label(folders, names, cfg, init, run_dir, work_dir, progress, say)
    times["reconstruct"] = sum(s["reconstruct_s"] for s in scenes)
    times["label"] = sum(s["label_s"] for s in scenes)

    # 2. Split by images.
    start = time.perf_counter()
    progress.start("split", 1)
    refs = [ref for refs_ in labelled.values() for ref in refs_]
    split = split_pairs(refs, cfg.holdout, cfg.seed)
    caches = {scene: _load(run_dir / "labels" / scene) for scene in labelled}
    usable = [p for p in split.train if _trainable(caches[p.scene][p.index])]
    _check_counts(split, usable, scenes, cfg)
    _check_split(run_dir, split)  # before the pairs of a run that resumes are replaced
    train_dir, heldout_dir = run_dir / "split" / "train", run_dir / "split" / "heldout"
    _write_pairs(train_dir, [caches[p.scene][p.index] for p in usable], [p.scene for p in usable], cfg)
    _write_pairs(heldout_dir, [caches[p.scene][p.index] for p in split.heldout], [p.scene for p in split.heldout], cfg)
    progress.advance()
    progress.update("")
    say(f"split: {_count(len(split.heldout), 'held-out pair')} among "
        f"{sum(len(v) for v in split.heldout_images.values())} held-out images, {_count(len(usable), 'training pair')}"
        + (f", {_count(split.dropped, 'pair')} across the two left out" if split.dropped else ""))
    times["split"] = time.perf_counter() - start

    # 3. The starting weights on the held-out pairs.
    start = time.perf_counter()
    before = {mode: _validate(init, heldout_dir, split.heldout, mode, cfg, progress, f"before {mode}")
              for mode in cfg.modes}
    times["before"] = time.perf_counter() - start

    # 4. Fine-tune.
    start = time.perf_counter()
    model_path, training = _train(cfg, init, train_dir, usable, run_dir, progress, say)
    times["training"] = time.perf_counter() - start

    # 5. The fine-tuned weights on the same pairs.
    start = time.perf_counter()
    after = {mode: _validate(model_path, heldout_dir, split.heldout, mode, cfg, progress, f"after {mode}")
             for mode in cfg.modes}
    times["after"] = time.perf_counter() - start

    reports: dict[str, str] = {}
    from ..evaluation.report import write_json

    for label, side in (("before", before), ("after", after)):
        for mode, report in side.items():
            path = run_dir / f"validate_{label}_{mode}.json"
            write_json(report, path)
            reports[f"{label}_{mode}"] = str(path)
    comparisons = [_compare(mode, before[mode], after[mode]) for mode in cfg.modes]
    result, clear = verdict(comparisons, len(split.heldout))
    message = _message(result, clear, comparisons, len(split.heldout), out)
    times["total"] = time.perf_counter() - started
    report = FinetuneReport(
        out=str(out), json=str(json_file), run=str(run_dir), work=str(work_dir), photos=[str(f) for f in folders],
        init=str(init), init_source=init_source, scenes=scenes, failed=failed,
        split={**split.to_dict(), "train_pairs": len(usable), "untrainable_pairs": len(split.train) - len(usable)},
        training=training, modes=comparisons, verdict=result, clear=clear, message=message, reports=reports,
        settings=asdict(cfg), times_s=times)
    _write_outputs(model_path, out, json_file, report)
    return report


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _check_inputs(folders: list[Path], out: Path, json_file: Path, force: bool, cfg: FinetuneConfig) -> list[str]:
    """Fail before any work: photo folders, output paths, caches to mix in."""
    from ..reconstruction.pairs import list_images

    if not folders:
        raise ImpError("no photo folder given")
    for target, what in ((out, "weights"), (json_file, "report")):
        if target.is_dir():
            raise ImpError(f"{target} is a directory; give a file name for the {what}")
        if target.exists() and not force:
            raise ImpError(f"{target} exists; give --force to overwrite it")
    if out.resolve() == json_file.resolve():
        raise ImpError(f"the weights and the report would both be {out}; give the weights a .pt name")
    names = [f.resolve().name for f in folders]
    if len(set(names)) != len(names):
        raise ImpError("two photo folders share a name; their reconstructions would collide under the work folder")
    for folder in folders:
        images = list_images(folder)  # ImpError: no such folder, or no images in it
        if len(images) < 3:
            raise ImpError(f"{folder}: {len(images)} image{'s' if len(images) != 1 else ''}; a collection to "
                           "fine-tune on needs overlapping views, some to train on and some held out")
    for cache in cfg.data:
        _open_data(cache, cfg.features)
    for target in (out, json_file):  # the weights and the report are the last things written
        target.parent.mkdir(parents=True, exist_ok=True)
    return names


def _open_data(path: str, features: str) -> Any:
    """A cache to mix in, refused when it holds other features."""
    from ..datasets.cache import load_cache

    meta = Path(path) / "cache.json"
    if meta.exists():
        built_with = json.loads(meta.read_text()).get("extractor", "rootsift")
        if built_with != features:
            raise ImpError(f"{path} holds {built_with} features, not {features}; mix in a cache of {features} features")
    try:
        return load_cache(path)
    except FileNotFoundError as exc:
        raise ImpError(str(exc)) from None


def _initial_weights(cfg: FinetuneConfig, run_dir: Path, say: Callable[[str], None]) -> tuple[Path, str]:
    """The weights to start from: `init`, the shipped ones, or an untrained network saved in RUN."""
    import torch

    from ..features import extractor_class
    from ..models.imp import IMP, IMPConfig, load_model, save_model
    from ..pipeline.matcher import find_matcher_weights

    if cfg.init:
        path, source = Path(cfg.init), "given"
    else:
        try:
            path, source = find_matcher_weights(cfg.features), "shipped"
        except ImpError:
            path, source = run_dir / "init.pt", "untrained"
            if not path.exists():
                torch.manual_seed(cfg.seed)
                config = IMPConfig(features=cfg.features, descriptor_dim=extractor_class(cfg.features).descriptor_dim)
                save_model(IMP(config), path, {"note": f"untrained: no {cfg.features} matcher weights were found"})
            say(f"no {cfg.features} matcher weights found: starting from an untrained network "
                "(a descriptor matcher with Sinkhorn)")
    model = load_model(path)  # ImpError for a missing or foreign file
    if model.config.features != cfg.features:
        raise ImpError(f"{path} was trained on {model.config.features} features, not {cfg.features}; "
                       f"give {cfg.features} weights to start from (--init)")
    return path.resolve(), source


def _check_settings(run_dir: Path, settings: dict[str, Any]) -> None:
    """Record the run's settings, or refuse a rerun that changes one (but for steps and the like)."""
    path = run_dir / SETTINGS_FILE
    settings = json.loads(json.dumps(settings))
    if path.exists():
        old = json.loads(path.read_text())
        for key in sorted(set(old) | set(settings)):
            if old.get(key) != settings.get(key):
                raise ImpError(f"{run_dir} holds a fine-tuning run made with other settings ({key}: {old.get(key)}, "
                               f"now {settings.get(key)}); give another run folder (--run) or delete it")
        return
    from ..io.results import write_json_atomic

    write_json_atomic(path, settings)


def _auto_pairs(count: int) -> str:
    """imp data sfm's choice: exhaustive pairs for small folders, retrieval beyond."""
    return "exhaustive" if count <= 30 else "retrieval:15"


class _Named:
    """Progress of one folder among several: its name before each note."""

    def __init__(self, progress: Any, name: str, several: bool):
        self.progress, self.prefix = progress, f"{name}: " if several else ""

    def start(self, stage: str, total: int) -> None:
        self.progress.start(stage, total)

    def update(self, note: str) -> None:
        self.progress.update(self.prefix + note if note else "")

    def advance(self) -> None:
        self.progress.advance()


def _label(folders: list[Path], names: list[str], cfg: FinetuneConfig, init: Path, run_dir: Path, work_dir: Path,
           progress: Any, say: Callable[[str], None]) -> tuple[list[dict], dict[str, str], dict[str, list[PairRef]]]:
    """build_sfm_cache on each folder; labels in RUN/labels/<name>, made afresh (cheap) every run."""
    from ..datasets.sfm import build_sfm_cache
    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions
    from ..reconstruction import MapperOptions
    from ..reconstruction.pairs import list_images

    if cfg.threads:
        import cv2

        cv2.setNumThreads(int(cfg.threads))  # SIFT and RANSAC; the Matcher sets torch's
    matcher = Matcher(MatcherOptions(features=cfg.features, mode=cfg.mode, max_keypoints=cfg.max_keypoints,
                                     resize=cfg.resize, threads=cfg.threads, device=cfg.device,
                                     weights=str(init), feature_weights=cfg.feature_weights, colour=cfg.colour))
    mapper = MapperOptions(threads=cfg.threads or -1)  # one thread makes the models reproducible
    scenes, failed, labelled = [], {}, {}
    for folder, name in zip(folders, names):
        labels = run_dir / "labels" / name
        shutil.rmtree(labels, ignore_errors=True)
        spec = cfg.pairs if cfg.pairs != "auto" else _auto_pairs(len(list_images(folder)))
        try:
            report = build_sfm_cache(folder, labels, work_dir / name, matcher, pairs=spec, max_pairs=cfg.max_pairs,
                                     min_shared=cfg.min_shared, seed=cfg.seed, match_px=cfg.match_px,
                                     unmatched_px=cfg.unmatched_px, mapper=mapper,
                                     progress=_Named(progress, name, len(folders) > 1))
        except (ImpError, OSError) as exc:  # one folder with no model must not stop the others
            failed[name] = str(exc).strip().splitlines()[0]
            say(f"{name}: {failed[name]}")
            continue
        scenes.append(report.to_dict())
        labelled[name] = [PairRef(name, i, a, b) for i, (a, b) in enumerate(report.pair_names)]
        say(f"{name}: {report.registered} of {report.images} images registered, {report.points} 3D points, "
            f"{report.pairs} pairs labelled ({report.matches_per_pair:.0f} matches a pair)")
    if not labelled:
        raise ImpError("no photo folder could be labelled: " + "; ".join(f"{k}: {v}" for k, v in failed.items()))
    return scenes, failed, labelled


def _load(path: Path) -> Any:
    from ..datasets.cache import load_cache

    return load_cache(path)


def _trainable(pair: dict) -> bool:
    """The trainer's rule: enough keypoints in both views and enough matches to learn from."""
    from .trainer import TrainConfig

    n = min(len(pair["keypoints0"]), len(pair["keypoints1"]))
    return n >= TrainConfig.min_keypoints and len(pair["matches"]) >= MIN_TRAIN_MATCHES


def _check_counts(split: Split, usable: list[PairRef], scenes: list[dict], cfg: FinetuneConfig) -> None:
    if len(split.heldout) >= cfg.min_heldout_pairs and len(usable) >= cfg.min_train_pairs:
        return
    labelled = sum(s["pairs"] for s in scenes)
    registered = sum(s["registered"] for s in scenes)
    held_images = sum(len(v) for v in split.heldout_images.values())
    detail = f"{len(split.heldout)} held-out and {len(usable)} training pairs"
    if len(usable) < len(split.train):
        detail += f" ({len(split.train) - len(usable)} more with too few keypoints or matches to train on)"
    if split.dropped:
        detail += f", {split.dropped} pairs joining a held-out and a training image left out"
    raise ImpError(
        f"{labelled} pair{'s' if labelled != 1 else ''} labelled among {registered} registered images; holding out "
        f"{held_images} images (fraction {cfg.holdout:g}) leaves {detail}; fine-tuning needs at least "
        f"{cfg.min_heldout_pairs} held-out and {cfg.min_train_pairs} training pairs: add overlapping photos "
        "(or folders), or change the held-out fraction")


def _write_pairs(folder: Path, items: list[dict], scenes: list[str], cfg: FinetuneConfig) -> None:
    """Cached pairs into a cache folder of their own (seeds renumbered 0..n-1), made afresh."""
    from ..datasets.cache import check_spec, shard_name, write_shard
    from ..features.base import Features

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    check_spec(folder, {"source": "finetune", "extractor": cfg.features, "max_keypoints": cfg.max_keypoints,
                        "resize": cfg.resize})
    if not items:
        return
    records = []
    for seed, (item, scene) in enumerate(zip(items, scenes)):
        f0, f1 = (Features(item[f"keypoints{v}"], item[f"scores{v}"], item[f"descriptors{v}"],
                           (int(item[f"image_size{v}"][0]), int(item[f"image_size{v}"][1]))) for v in (0, 1))
        records.append({"seed": seed, "kind": scene[:16], "f0": f0, "f1": f1, "K0": item["K0"], "K1": item["K1"],
                        "R": item["R"], "t": item["t"], "matches": item["matches"], "unmatched0": item["unmatched0"],
                        "unmatched1": item["unmatched1"]})
    write_shard(folder / shard_name(0, len(records)), records)


def _check_split(run_dir: Path, split: Split) -> None:
    """A resumed training run must train on the pairs it started with."""
    from ..io.results import write_json_atomic

    path = run_dir / SPLIT_FILE
    now = json.loads(json.dumps(split.to_dict()))
    if path.exists() and (run_dir / "training" / "checkpoint.pt").exists():
        if json.loads(path.read_text()) != now:
            raise ImpError(f"the labelled pairs changed since {run_dir} started training (photos added or removed, "
                           "or another reconstruction); give another run folder (--run) or delete it")
    write_json_atomic(path, now)


def _validate(weights: Path, heldout_dir: Path, pairs: list[PairRef], mode: str, cfg: FinetuneConfig, progress: Any,
              stage: str) -> Any:
    """training.validate on the held-out cache, its records named by folder and image."""
    from .validate import validate

    progress.start(stage, len(pairs))
    done = 0

    def update(finished: int, total: int) -> None:
        nonlocal done
        for _ in range(finished - done):
            progress.advance()
        done = max(done, finished)

    report = validate(str(weights), str(heldout_dir), len(pairs), cfg.threads, blocks=True, progress=update,
                      mode=mode, features=cfg.features)
    records = report.sets[0].records
    for k, (record, ref) in enumerate(zip(records, pairs)):
        records[k] = replace(record, name0=f"{ref.scene}/{ref.name0}", name1=f"{ref.scene}/{ref.name1}")
    progress.update("")
    return report


def _summary(report: Any) -> dict[str, Any]:
    from ..evaluation.report import report_to_dict

    return report_to_dict(report)["sets"][0]["methods"][0]


def _compare(mode: str, before: Any, after: Any) -> ModeComparison:
    from ..evaluation.paired import paired_auc_difference

    errors_before = [r.error for r in before.sets[0].records]
    errors_after = [r.error for r in after.sets[0].records]
    (gap,) = paired_auc_difference(errors_after, errors_before, (10.0,))
    return ModeComparison(mode, _summary(before), _summary(after), gap.difference, (gap.low, gap.high),
                          gap.prob_a_better)


def _train(cfg: FinetuneConfig, init: Path, train_dir: Path, usable: list[PairRef], run_dir: Path, progress: Any,
           say: Callable[[str], None]) -> tuple[Path, dict[str, Any]]:
    """The trainer on the training pairs (and the mixed-in caches), resumable from RUN/training."""
    from ..datasets.cache import ConcatPairs, load_cache
    from ..features import extractor_class
    from ..models.imp import IMPConfig
    from .trainer import Trainer, TrainConfig, config_dict

    photos = load_cache(train_dir)
    pairs: Any = photos
    if cfg.data:
        extra_parts = [_open_data(d, cfg.features) for d in cfg.data]
        extra = extra_parts[0] if len(extra_parts) == 1 else ConcatPairs(extra_parts)
        pairs = MixedPairs(photos, extra, cfg.data_fraction) if cfg.data_fraction > 0 else photos
    out_dir = run_dir / "training"
    tcfg = TrainConfig(train_dir=[str(train_dir), *cfg.data], out_dir=str(out_dir), steps=cfg.steps,
                       batch_size=cfg.batch_size, num_keypoints=cfg.num_keypoints, lr=cfg.lr,
                       warmup_steps=cfg.warmup_steps, decay_start=cfg.decay_start, seed=cfg.seed, device=cfg.device,
                       threads=cfg.threads, checkpoint_every=max(1, min(50, cfg.steps)), val_every=cfg.steps,
                       crop_probability=cfg.crop_probability, init_weights=str(init),
                       # The trainer takes the network from `init`; this only names its feature type.
                       model=IMPConfig(features=cfg.features,
                                       descriptor_dim=extractor_class(cfg.features).descriptor_dim))
    every = max(1, cfg.steps // 10)
    losses: list[float] = []

    class _Reporting(Trainer):
        """The trainer, telling the progress bar about each step."""

        def train_step(self) -> dict[str, float]:
            record = super().train_step()
            losses.append(record["loss"])
            progress.advance()
            progress.update(f"loss {record['loss']:.3f}")
            if self.step % every == 0 or self.step == self.cfg.steps:
                say(f"step {self.step}/{self.cfg.steps} loss {np.mean(losses[-every:]):.3f}")
            return record

    # Only the trainer's notes ("resumed from ..."), not its step lines: log.jsonl has those.
    trainer = _Reporting(tcfg, pairs, None,
                         log=lambda line: None if line.startswith("step ") else say(line))
    first = trainer.step
    progress.start("training", max(0, cfg.steps - first))
    (out_dir / "train_config.json").write_text(json.dumps({"time": time.time(), **config_dict(trainer.cfg)}, indent=1))
    start = time.perf_counter()
    model_path = trainer.run()
    seconds = time.perf_counter() - start
    progress.update("")
    done = max(0, trainer.step - first)
    return model_path, {"run": str(out_dir), "steps": cfg.steps, "resumed_at": first, "steps_now": done,
                        "seconds": seconds, "sec_per_step": seconds / done if done else None,
                        "photo_pairs": len(usable), "data": list(cfg.data),
                        "data_fraction": cfg.data_fraction if cfg.data else 0.0,
                        "final_loss": float(np.mean(losses[-every:])) if losses else None,
                        "lr": cfg.lr, "batch_size": cfg.batch_size, "num_keypoints": cfg.num_keypoints}


def _write_outputs(model_path: Path, out: Path, json_file: Path, report: FinetuneReport) -> None:
    """The weights (imp_rootsift.pt's format, provenance in the metadata), then the report."""
    from ..io.results import write_json_atomic
    from ..models.imp import load_weights, save_model
    from .trainer import relative_paths

    model, meta = load_weights(model_path)
    # Paths relative to the weights' folder: no absolute path of this machine travels with them.
    where = relative_paths({"photos": list(report.photos), "init": report.init, "report": report.json}, out.parent)
    summary = {**where, "heldout_pairs": report.split["heldout_pairs"],
               "train_pairs": report.split["train_pairs"], "verdict": report.verdict,
               "auc10": {m.mode: {"before": m.before["auc"]["10"], "after": m.after["auc"]["10"]} for m in report.modes}}
    save_model(model, out, {**meta, "finetune": summary})
    write_json_atomic(json_file, _finite(report.to_dict()))


def _finite(value: Any) -> Any:
    """inf / NaN (no pose) as null: the report stays strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value
