"""Reading ``.npz`` files from third parties without letting them run code.

``np.load`` with pickles allowed unpickles object arrays, and a pickle can call any
function (``os.system`` included). MegaDepth's ``scene_info`` files do hold object arrays (of
path strings, of per-image arrays, with None for missing images), so pickles cannot be
refused outright. Here they are read by an unpickler that only knows the few numpy classes
that rebuild arrays, dtypes and scalars; any other global in the stream is refused before
anything is called.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from typing import Any

import numpy as np

from ..errors import ImpError

#: The globals an object array of arrays, strings, numbers and None needs, and nothing else.
#: numpy 2 writes ``numpy._core``; files written by numpy 1 say ``numpy.core``.
_ALLOWED_GLOBALS = {
    (module, name)
    for module in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    # Protocol-2 pickles (numpy 1 under Python 2 compatibility) spell bytes this way.
    ("_codecs", "encode"),
}


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain values; refuses every other class or function."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"refused to load {module}.{name}")
        return super().find_class(module, name)


def _read_member(data: bytes) -> np.ndarray:
    """One ``.npy`` member: plain arrays as numpy reads them, object arrays unpickled safely."""
    stream = io.BytesIO(data)
    version = np.lib.format.read_magic(stream)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    if not dtype.hasobject:
        stream.seek(0)
        return np.lib.format.read_array(stream, allow_pickle=False)
    # numpy writes an object array as pickle.dump(array) right after the header.
    array = _ArrayUnpickler(stream).load()
    if not isinstance(array, np.ndarray) or array.shape != tuple(shape):
        raise pickle.UnpicklingError("the pickled object is not the array the header announces")
    return array


def load_npz(path: str | os.PathLike, what: str = "file") -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, by name; ImpError (one line) for anything unsafe or broken.

    Object arrays may hold arrays, strings, numbers and None; a file whose pickles name any
    other class or function is refused without running it. `what` names the file in errors.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            arrays = {}
            for member in archive.namelist():
                name = member[:-4] if member.endswith(".npy") else member
                arrays[name] = _read_member(archive.read(member))
            return arrays
    except pickle.UnpicklingError as exc:
        raise ImpError(f"refused to read {what} {path}: it holds pickled objects other than arrays, "
                       f"strings and numbers ({exc})") from None
    except FileNotFoundError:
        raise ImpError(f"{what} not found: {path}") from None
    except zipfile.BadZipFile:
        raise ImpError(f"cannot read {what} {path}: not an .npz file (not a zip archive)") from None
    except Exception as exc:  # noqa: BLE001 - numpy and pickle raise many types for bad data
        raise ImpError(f"cannot read {what} {path}: {type(exc).__name__}: {exc}".splitlines()[0]) from None
