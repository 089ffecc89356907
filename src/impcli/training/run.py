"""Run a training job: data (built if asked), trainer, final weights. Used by `imp train`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

from ..errors import ImpError
from .trainer import Trainer, TrainConfig, config_dict


def _open_caches(paths: str | list[str], features: str):
    """One cache folder, or several read as one (each must hold `features`)."""
    from ..datasets.cache import ConcatPairs

    if isinstance(paths, (str, Path)):
        return open_cache(str(paths), features)
    parts = [open_cache(p, features) for p in paths]
    return parts[0] if len(parts) == 1 else ConcatPairs(parts)


def cache_settings(path: str | Path) -> dict:
    """The settings a cache folder was built with (its cache.json), {} when it records none."""
    meta = Path(path) / "cache.json"
    try:
        settings = json.loads(meta.read_text())
    except (OSError, ValueError):
        return {}
    return settings if isinstance(settings, dict) else {}


def _built_with(settings: dict) -> str:
    """The feature type of a cache's settings (RootSIFT, the first type, for caches that record none)."""
    return str(settings.get("extractor", "rootsift"))


def cache_features(path: str | Path) -> str:
    """The feature type a cache folder holds."""
    return _built_with(cache_settings(path))


def open_cache(path: str, features: str):
    """The cache at `path`, as ImpError unless it exists and holds `features`."""
    from ..datasets.cache import load_cache

    settings = cache_settings(path)
    if settings:
        built_with = _built_with(settings)
        if built_with != features:
            raise ImpError(f"{path} holds {built_with} features, not {features}; build another cache")
    try:
        return load_cache(path)
    except FileNotFoundError as exc:
        raise ImpError(str(exc)) from None


def _build_cache(folder: str, *args, **kwargs) -> None:
    """datasets.cache.build_cache, with a folder of other settings as one ImpError line.

    A folder left by an earlier (failed) run with other settings is refused by the cache
    with a ValueError naming both settings; for a user that is bad input, not a bug.
    """
    from ..datasets.cache import build_cache

    try:
        build_cache(folder, *args, **kwargs)
    except ValueError as exc:
        raise ImpError(f"{str(exc).strip().splitlines()[0]} (or delete {folder} to rebuild it)") from None


def run_training(
    cfg: TrainConfig,
    generate: int = 0,
    generate_val: int = 0,
    workers: int = 1,
    texture_dir: str | None = None,
    feature_weights: str | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """Train until cfg.steps (resuming from cfg.out_dir), return the path of the final weights.

    generate / generate_val: synthetic pairs to build into cfg.train_dir / cfg.val_dir first
    (shards that exist are kept, so an interrupted build resumes).
    """
    if generate:
        if not isinstance(cfg.train_dir, (str, Path)):
            raise ImpError("give one training folder to generate data into")
        log(f"building {generate} synthetic training pairs in {cfg.train_dir}")
        _build_cache(cfg.train_dir, 0, generate, workers=workers, texture_dir=texture_dir,
                    extractor=cfg.model.features, extractor_weights=feature_weights)
    if generate_val and cfg.val_dir:
        # Seeds far from the training range: the validation scenes are never trained on.
        _build_cache(cfg.val_dir, 1_000_000, generate_val, workers=workers, texture_dir=texture_dir,
                    extractor=cfg.model.features, extractor_weights=feature_weights)
    features = cfg.model.features
    val = open_cache(cfg.val_dir, features) if cfg.val_dir else None
    _open_caches(cfg.train_dir, features)  # fail early and clearly when there is no data
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(cfg, lambda: _open_caches(cfg.train_dir, features), val, log=log)
    # The trainer's config: with init_weights, the network is the one in that file.
    (out / "train_config.json").write_text(json.dumps({"time": time.time(), **config_dict(trainer.cfg)}, indent=1))
    return trainer.run()
