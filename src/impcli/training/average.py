"""Averaging the weights of several fine-tunes of one model ("model soup").

    imp average A.pt B.pt [C.pt ...] --out SOUP.pt

Runs fine-tuned from the same weights with different seeds or data stay in one basin of the
loss, so their uniform average is a model of the same size and speed whose accuracy varies less
with the seed than any one run's (Wortsman et al., "Model soups", ICML 2022). Averaging runs
from different starts gives no such guarantee, so the files' own records of where each run
started are checked and a mismatch is an error unless ``allow_different_init`` is set.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import ImpError
from ..models.imp import IMP, load_weights


def _init_weights(meta: dict) -> str | None:
    return meta.get("train_config", {}).get("init_weights")


def average_models(paths: list[str | Path], allow_different_init: bool = False) -> tuple[IMP, dict]:
    """The uniform average of the networks in `paths`, and metadata naming its ingredients.

    Every file must describe the same network (config); an ImpError says which does not.
    """
    if len(paths) < 2:
        raise ImpError("averaging needs at least two weight files")
    loaded = [load_weights(p) for p in paths]
    models, metas = [m for m, _ in loaded], [meta for _, meta in loaded]
    config = models[0].config
    for path, model in zip(paths[1:], models[1:]):
        if model.config != config:
            raise ImpError(f"{path} describes a different network than {paths[0]}; they cannot be averaged")
    starts = {_init_weights(m) for m in metas}
    if len(starts) > 1 and not allow_different_init:
        raise ImpError(
            "these runs started from different weights (" + ", ".join(sorted(str(s) for s in starts))
            + "); their average is not a soup of one model (--allow-different-init averages them anyway)"
        )

    states = [m.state_dict() for m in models]
    averaged = {}
    for name, first in states[0].items():
        if first.is_floating_point():
            averaged[name] = torch.stack([s[name] for s in states]).mean(dim=0)
        else:  # integer buffers (counters, indices) are not averaged; they must agree
            if any(not torch.equal(s[name], first) for s in states[1:]):
                raise ImpError(f"the non-float tensor {name} differs between the files; they cannot be averaged")
            averaged[name] = first.clone()
    soup = IMP(config)
    soup.load_state_dict(averaged)
    meta = {"average_of": [str(p) for p in paths], "ingredients": metas}
    return soup.eval(), meta
