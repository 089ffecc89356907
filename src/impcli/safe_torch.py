"""Reading torch files (weights, checkpoints) as tensors and plain values only.

``torch.load`` with ``weights_only=True`` refuses any class or function a pickle names, so a
planted file cannot run code. Its errors are long and generic; here they become one line
saying what is wrong with the file.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import torch

from .errors import ImpError


def describe_load_failure(exc: BaseException) -> str:
    """What is wrong with a file torch.load refused, in words (not a bare class name)."""
    text = str(exc)
    if "GLOBAL" in text or "Unsupported global" in text:
        return "it holds objects other than tensors and plain values (refused unread)"
    if isinstance(exc, EOFError):
        return "it is truncated"
    return "unpickling failed (not a torch file, or a corrupt one)"


def torch_load(path: str | os.PathLike, device: torch.device | str = "cpu") -> Any:
    """torch.load(path, weights_only=True), without torch's warning about pickle protocols other
    than its own: two lines on stderr before the data or the one-line error the user needs."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
        return torch.load(path, map_location=device, weights_only=True)


def load_tensors(path: str | os.PathLike, what: str, device: torch.device | str = "cpu") -> Any:
    """torch.load(path, weights_only=True); ImpError "cannot read <what> PATH: not a <what> file: ..."."""
    try:
        return torch_load(path, device)
    except FileNotFoundError:
        raise ImpError(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise ImpError(f"{what} is a directory, not a file: {path}") from None
    except Exception as exc:  # noqa: BLE001 - torch.load raises many types for a bad file
        raise ImpError(f"cannot read {what} {path}: not a {what} file: {describe_load_failure(exc)}") from None
