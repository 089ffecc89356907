"""Writing JSON results so that a crash never leaves a half-written file behind.

A file is written to a temporary file in the same folder, then renamed over the target:
readers see the old file or the new one. The batch's HDF5 stores are in
:mod:`impcli.batch.stores`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

# --- JSON ------------------------------------------------------------------------------------


def _json_ready(value: Any) -> Any:
    """numpy scalars and arrays to Python; NaN and infinity (not JSON) to None."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def to_json(data: Any, indent: int | None = None) -> str:
    """Strict JSON text (no NaN) for dictionaries holding numpy values."""
    return json.dumps(_json_ready(data), indent=indent, allow_nan=False)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write `text` to `path` via a temporary file in the same folder and a rename."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates the file private (0600); give it the permissions of a normal file.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> Path:
    """Write `data` as JSON to `path` atomically: readers see the old file or the new one."""
    return write_text_atomic(path, to_json(data, indent=1) + "\n")
