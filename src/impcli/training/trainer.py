"""The training loop: resumable, seeded, logged, the same code on CPU and CUDA."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import ImpError
from ..devices import resolve_device, set_threads
from ..safe_torch import load_tensors
from ..models.imp import IMP, IMPConfig, load_model, save_model
from ..models.sinkhorn import mutual_matches
from .augment import random_crop
from .losses import LossWeights, total_loss
from .sampling import collate, sample_keypoints


@dataclass
class TrainConfig:
    """A training run. Everything needed to reproduce it is here and in the model config."""

    train_dir: str | list[str]  # one cache folder, or several read as one
    out_dir: str
    val_dir: str | None = None
    steps: int = 6000
    batch_size: int = 4
    num_keypoints: int = 512
    min_keypoints: int = 128  # pairs with fewer keypoints in an image are not used
    lr: float = 3e-4
    warmup_steps: int = 200
    decay_start: float = 0.7  # fraction of steps after which the rate decays to lr * final_lr_ratio
    final_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    checkpoint_every: int = 100
    val_every: int = 500
    val_pairs: int = 100
    reload_every: int = 200  # re-list the training cache: it may still be growing
    # Fill a batch with pairs holding at least as many keypoints as its first pair, so samples
    # keep the counts the data has instead of the smallest of the batch (the shipped weights
    # were trained without it).
    group_by_size: bool = False
    # Crop each view of this fraction of the training pairs to a random window of
    # crop_min_fraction..1 of its side (impcli.training.augment). 0 draws exactly as before.
    crop_probability: float = 0.0
    crop_min_fraction: float = 0.6
    loss: LossWeights = field(default_factory=LossWeights)
    model: IMPConfig = field(default_factory=IMPConfig)
    # Weights to start from (fine-tuning); their network config replaces `model`. A run that
    # resumes from its checkpoint ignores it.
    init_weights: str | None = None


def learning_rate(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    start = int(cfg.decay_start * cfg.steps)
    if step < start:
        return cfg.lr
    progress = min(1.0, (step - start) / max(1, cfg.steps - start))
    return cfg.lr * (cfg.final_lr_ratio + (1 - cfg.final_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def block_precision_recall(
    outputs: list[torch.Tensor], batch: dict, threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per block: (correct, predicted, ground-truth) match counts summed over the batch."""
    correct, predicted, total = (np.zeros(len(outputs)) for _ in range(3))
    for t, log_p in enumerate(outputs):
        matches0, _ = mutual_matches(log_p, threshold)
        for b, gt in enumerate(batch["gt_matches"]):
            m0 = matches0[b]
            predicted[t] += int((m0 >= 0).sum())
            total[t] += len(gt)
            if len(gt):
                correct[t] += int((m0[gt[:, 0]] == gt[:, 1]).sum())
    return correct, predicted, total


class Trainer:
    """Owns the model, optimizer and data; `run` trains until cfg.steps, resuming if it can."""

    def __init__(self, cfg: TrainConfig, train_pairs, val_pairs=None, log: Callable[[str], None] = print):
        """train_pairs: a sequence of cached pairs, or a callable returning one (called again
        every cfg.reload_every steps, so training can start while the cache is being built)."""
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        if cfg.threads:
            set_threads(cfg.threads)
        # Sharp Sinkhorn assignments underflow into denormal floats, which x86 CPUs compute
        # 10-100x slower; flushing them to zero changes no result that matters.
        torch.set_flush_denormal(True)
        torch.manual_seed(cfg.seed)
        self._train_source = train_pairs
        self.train_pairs = train_pairs() if callable(train_pairs) else train_pairs
        self.val_pairs = val_pairs
        self.log = log
        self.out = Path(cfg.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.model = self._initial_model().to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.step = 0
        self.rng = np.random.default_rng(cfg.seed)
        self._resume()

    def _initial_model(self) -> IMP:
        if not self.cfg.init_weights:
            return IMP(self.cfg.model)
        model = load_model(self.cfg.init_weights)
        if model.config.features != self.cfg.model.features:
            raise ImpError(
                f"{self.cfg.init_weights} was trained on {model.config.features} features, not {self.cfg.model.features}"
            )
        # The network is the one in the file; keep the config that is saved with checkpoints true.
        self.cfg = replace(self.cfg, model=model.config)
        self.log(f"starting from {self.cfg.init_weights}")
        return model.train()

    # -- checkpoints -------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def _resume(self) -> None:
        if not self.checkpoint_path.exists():
            return
        blob = load_checkpoint(self.checkpoint_path, self.device)
        try:
            self.model.load_state_dict(blob["model"])
            self.optimizer.load_state_dict(blob["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise ImpError(f"{self.checkpoint_path} is a checkpoint of another network or optimizer "
                           f"({str(exc).strip().splitlines()[0]}); use another --out folder") from None
        self.step = int(blob["step"])
        self.rng.bit_generator.state = blob["rng"]
        torch.set_rng_state(blob["torch_rng"])
        self.log(f"resumed from {self.checkpoint_path} at step {self.step}")

    def save_checkpoint(self) -> None:
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(
            {
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "step": self.step,
                "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "config": config_dict(self.cfg),
            },
            tmp,
        )
        tmp.replace(self.checkpoint_path)

    # -- data --------------------------------------------------------------------------------
    def _batch(self, pairs, rng: np.random.Generator) -> dict:
        """batch_size pairs with the same number of keypoints: num_keypoints, or fewer when a
        chosen pair has fewer (low-texture scenes matter, indoor scenes look like them)."""
        chosen: list[dict] = []
        target = self.cfg.min_keypoints
        draws = 0
        while len(chosen) < self.cfg.batch_size:
            pair = self._maybe_crop(pairs[int(rng.integers(len(pairs)))], rng)
            if not self._trainable(pair):
                continue
            n = _keypoint_count(pair)
            draws += 1
            # With grouping, later pairs must hold the first one's count (capped); after many
            # misses any valid pair is taken, so a batch always fills.
            if self.cfg.group_by_size and chosen and n < target and draws < 50 * self.cfg.batch_size:
                continue
            if not chosen:
                target = min(self.cfg.num_keypoints, n)
            chosen.append(pair)
        size = min(self.cfg.num_keypoints, *(_keypoint_count(p) for p in chosen))
        samples = [sample_keypoints(p, size, rng) for p in chosen]
        return collate([s for s in samples if s is not None], self.device)

    def _maybe_crop(self, pair: dict, rng: np.random.Generator) -> dict:
        """The pair, cropped with probability crop_probability; uncropped when the crop leaves
        too few keypoints or matches to train on."""
        if self.cfg.crop_probability <= 0 or rng.random() >= self.cfg.crop_probability:
            return pair
        cropped = random_crop(pair, self.cfg.crop_min_fraction, rng)
        return cropped if self._trainable(cropped) else pair

    def _trainable(self, pair: dict) -> bool:
        """Enough keypoints in both images and enough GT matches to learn from."""
        return _keypoint_count(pair) >= self.cfg.min_keypoints and len(pair["matches"]) >= 16

    def _forward(self, batch: dict) -> list[torch.Tensor]:
        if self.device.type == "cuda":
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return [o.float() for o in self.model(batch)]
        return self.model(batch)

    # -- loop --------------------------------------------------------------------------------
    def train_step(self) -> dict[str, float]:
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.cfg, self.step)
        if callable(self._train_source) and self.step % self.cfg.reload_every == 0:
            self.train_pairs = self._train_source()
        batch = self._batch(self.train_pairs, self.rng)
        outputs = self._forward(batch)
        loss, parts = total_loss(outputs, batch, self.cfg.loss, self.cfg.model.match_threshold)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if torch.isfinite(grad_norm):
            self.optimizer.step()
        self.step += 1
        return {"loss": loss.item(), "grad_norm": grad_norm.item(), **parts}

    @torch.no_grad()
    def validate(self) -> dict[str, list[float]]:
        """Per-block precision and recall on a fixed set of validation samples."""
        self.model.eval()
        rng = np.random.default_rng(12345)  # the same samples every time
        n = min(self.cfg.val_pairs, len(self.val_pairs))
        correct = predicted = total = 0
        for i in range(n):  # one pair at a time: their keypoint counts differ
            pair = self.val_pairs[i]
            size = min(self.cfg.num_keypoints, len(pair["keypoints0"]), len(pair["keypoints1"]))
            sample = sample_keypoints(pair, size, rng) if size >= self.cfg.min_keypoints else None
            if sample is None:
                continue
            batch = collate([sample], self.device)
            c, p, t = block_precision_recall(self._forward(batch), batch, self.cfg.model.match_threshold)
            correct, predicted, total = correct + c, predicted + p, total + t
        precision = (np.asarray(correct) / np.maximum(predicted, 1)).tolist()
        recall = (np.asarray(correct) / np.maximum(total, 1)).tolist()
        return {"precision": precision, "recall": recall}

    def run(self) -> Path:
        log_file = (self.out / "log.jsonl").open("a")
        t0, since = time.time(), self.step
        while self.step < self.cfg.steps:
            record = self.train_step()
            if self.step % 10 == 0 or self.step == self.cfg.steps:
                rate = (time.time() - t0) / max(1, self.step - since)
                record.update(step=self.step, lr=learning_rate(self.cfg, self.step - 1), sec_per_step=rate)
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()
                self.log(
                    f"step {self.step}/{self.cfg.steps} loss {record['loss']:.3f} "
                    f"(assign {record['assignment']:.3f} pose {record['pose']:.3f}) {rate:.2f}s/step"
                )
            if self.val_pairs is not None and (self.step % self.cfg.val_every == 0 or self.step == self.cfg.steps):
                val = self.validate()
                log_file.write(json.dumps({"step": self.step, "val": val}) + "\n")
                log_file.flush()
                self.log(
                    f"val step {self.step}: precision "
                    + " ".join(f"{p:.2f}" for p in val["precision"])
                    + " | recall "
                    + " ".join(f"{r:.2f}" for r in val["recall"])
                )
            if self.step % self.cfg.checkpoint_every == 0 or self.step == self.cfg.steps:
                self.save_checkpoint()
                self.export(self.out / "model.pt")
        log_file.close()
        return self.out / "model.pt"

    def export(self, path: Path) -> None:
        meta = {"train_config": portable_config_dict(self.cfg), "step": self.step}
        save_model(self.model, path, meta)


#: What a checkpoint holds; everything is a tensor or a plain value, so it loads with weights_only.
CHECKPOINT_KEYS = ("model", "optimizer", "step", "rng", "torch_rng", "config")


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict:
    """A training checkpoint, unpickled with weights_only=True: tensors and plain values only.

    A checkpoint is a file in the run folder that anyone with write access could replace;
    full unpickling would run whatever code it names. ImpError (one line) for anything else.
    """
    blob = load_tensors(path, "training checkpoint", device)
    if not isinstance(blob, dict):
        raise ImpError(f"not a training checkpoint: {path} (holds a {type(blob).__name__}, not a dict); "
                       "delete it to start afresh")
    missing = [key for key in CHECKPOINT_KEYS if key not in blob]
    if missing:
        raise ImpError(f"not a training checkpoint: {path} (missing key {', '.join(missing)}); "
                       "delete it to start afresh")
    return blob


def _keypoint_count(pair: dict) -> int:
    return min(len(pair["keypoints0"]), len(pair["keypoints1"]))


def config_dict(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["model"] = cfg.model.to_dict()
    return d


#: TrainConfig's fields that name files or folders.
PATH_FIELDS = ("train_dir", "out_dir", "val_dir", "init_weights")


def portable_config_dict(cfg: TrainConfig) -> dict:
    """`config_dict` for a file that leaves the machine (shipped weights' metadata): the run
    folder by its name, every other path relative to the run folder, so that no absolute path
    of the training machine (its home or data folders) travels with the weights."""
    d = config_dict(cfg)
    return {**d, **relative_paths({k: d[k] for k in PATH_FIELDS}, Path(cfg.out_dir))}


def relative_paths(fields: dict, run: Path) -> dict:
    """Each path of `fields` (a str, a list of them, or None) relative to the run folder `run`;
    `out_dir` becomes the run folder's name."""

    def relative(path: str) -> str:
        return Path(os.path.relpath(Path(path).absolute(), run.absolute())).as_posix()

    out: dict[str, object] = {}
    for key, value in fields.items():
        if key == "out_dir" and value is not None:
            out[key] = Path(value).name
        elif isinstance(value, list):
            out[key] = [relative(v) for v in value]
        else:
            out[key] = None if value is None else relative(value)
    return out
