"""Choosing the torch device: one rule for matching, training and benchmarks."""

from __future__ import annotations

import torch

from .errors import ImpError


def resolve_device(name: str) -> torch.device:
    """'auto' picks CUDA when it is there, else the CPU; an unavailable or unknown device is an ImpError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ImpError(f"device {name!r} asked for, but CUDA is not available (try --device cpu)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ImpError(f"unknown device {name!r}; use cpu, cuda or auto") from None
