"""Rewrite a matcher weights file's training metadata with paths relative to its run folder.

    python tools/portable_weights_meta.py weights/imp_rootsift.pt [more.pt ...]

Weights exported before `training.trainer.portable_config_dict` recorded the training machine's
absolute folders (its home and data paths) in `meta["train_config"]`. This rewrites those
fields as `export` now writes them (the run folder by its name, the rest relative to it) and
leaves the config and every tensor as they were; it checks that before replacing the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from impcli.training.trainer import PATH_FIELDS, relative_paths


def rewrite(path: Path) -> dict:
    """Rewrite `path` in place; return the new train_config's path fields."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    config = blob["meta"]["train_config"]
    run = Path(config["out_dir"])
    if not run.is_absolute():
        return {k: config.get(k) for k in PATH_FIELDS}  # already portable
    config.update(relative_paths({k: config.get(k) for k in PATH_FIELDS}, run))
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    before = torch.load(path, map_location="cpu", weights_only=True)
    after = torch.load(tmp, map_location="cpu", weights_only=True)
    same = before["config"] == after["config"] and before["state_dict"].keys() == after["state_dict"].keys() and all(
        torch.equal(before["state_dict"][k], after["state_dict"][k]) for k in before["state_dict"])
    if not same:
        tmp.unlink()
        raise SystemExit(f"{path}: the rewritten file's tensors differ; left unchanged")
    tmp.replace(path)
    return {k: config.get(k) for k in PATH_FIELDS}


def main(paths: list[str]) -> None:
    for name in paths:
        print(name, rewrite(Path(name)))


if __name__ == "__main__":
    main(sys.argv[1:])
