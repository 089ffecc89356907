"""The batch's HDF5 stores, written so that a crash never leaves a half-written file behind.

`features.h5` holds one group per image and `matches.h5` one group per pair. Each write opens
the file, writes one group, sets its `complete` attribute LAST, flushes and closes. A process
killed between writes leaves a closed, valid file; a group without `complete` (killed during
its write) counts as missing and is rewritten on resume. Ctrl-C and SIGTERM are held back
during a write, so they too land between writes.

Group names escape image names reversibly (`escape_name`), so that names with '/' (subfolders)
or '%' cannot collide; the true names are stored as attributes.

Both files are also in hloc's layout, so that hloc's `reconstruction`, `triangulation` and
`localize_sfm` read them unchanged: per image `keypoints` (N, 2), `descriptors` as D x N,
`scores`, `image_size`; per pair, at hloc's pair name (`names_to_pair`: '/' in a name
becomes '-', the two joined by '/'), `matches0` (index into image 1 or -1 for each keypoint
of image 0) and `matching_scores0`. Where hloc's path differs from the escaped one (a
subfolder, say) a soft link at hloc's path points to our group. The file attribute
`layout` says so; files written before it are refused with the fix. Each image and each pair is
read and written on its own (`write`, `read`, `in`), which is what shards of a larger run
build on.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Iterator, TypeVar
from urllib.parse import quote

import h5py
import numpy as np

from .. import __version__

from ..errors import ImpError
from ..features.base import Features
from ..io.results import to_json
from ..pipeline.trace import trace_from_dicts, trace_to_dicts

#: Written last in every group: a group without it was interrupted and is rewritten.
COMPLETE = "complete"
#: The `layout` attribute of files in hloc's layout (descriptors D x N, matches0).
LAYOUT = "hloc"

# How long to wait for another process (an h5py reader, say) to release its lock on a file.
_LOCK_WAIT_S = 10.0


# --- names -----------------------------------------------------------------------------------


def escape_name(name: str) -> str:
    """An image name as one HDF5 path component: '/', '%' and other odd characters escaped."""
    if not name:
        raise ImpError("empty image name")
    escaped = quote(name, safe=" -_.,;=@()[]{}~!$&'")
    # '.' and '..' are not usable as HDF5 link names.
    return escaped.replace(".", "%2E") if set(escaped) == {"."} else escaped


def pair_key(name0: str, name1: str) -> str:
    """The group of a pair in matches.h5: `escaped(name0)/escaped(name1)`."""
    return f"{escape_name(name0)}/{escape_name(name1)}"


def hloc_pair_name(name0: str, name1: str) -> str:
    """hloc's name of a pair (hloc.utils.parsers.names_to_pair)."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def _is_link(f: h5py.File, path: str) -> bool:
    return isinstance(f.get(path, getlink=True), h5py.SoftLink)


def _link_for_hloc(f: h5py.File, hloc_path: str, key: str) -> None:
    """A soft link at hloc's path to our group, where the two differ and hloc's is free."""
    if hloc_path == key:
        return
    if hloc_path in f:
        if not _is_link(f, hloc_path):
            return  # another image's (or pair's) real group: leave it
        del f[hloc_path]
    f[hloc_path] = h5py.SoftLink(f"/{key}")


# --- signals ---------------------------------------------------------------------------------


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold back SIGINT, SIGTERM and SIGHUP while a group is written; deliver them after.

    Only SIGKILL (and power loss) can then interrupt a write. Only the main thread can
    change the mask for Python's handlers, and Windows has no masks: there, nothing is held.
    """
    held = {signal.SIGINT, signal.SIGTERM} | ({signal.SIGHUP} if hasattr(signal, "SIGHUP") else set())
    usable = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
    if not usable:
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


# --- HDF5 ------------------------------------------------------------------------------------


@contextlib.contextmanager
def _open_h5(path: Path, mode: str) -> Iterator[h5py.File]:
    """Open an HDF5 file, waiting a little for another reader's lock; ImpError if unreadable."""
    deadline = time.monotonic() + _LOCK_WAIT_S
    while True:
        try:
            f = h5py.File(path, mode)
            break
        except OSError as exc:
            if mode == "r" and not path.exists():
                raise
            # HDF5 locks open files; a reader elsewhere (h5ls, a notebook) holds it briefly.
            if "unable to lock file" in str(exc).lower():
                if time.monotonic() > deadline:
                    raise ImpError(f"{path} is locked by another process; close it and rerun") from None
                time.sleep(0.1)
                continue
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ImpError(
                f"{path} is not a readable HDF5 file ({first}); move it away to start afresh"
            ) from None
    try:
        yield f
    except OSError as exc:
        if mode != "r":
            raise  # a full disk, say: the CLI reports it as it is
        # HDF5 found a damaged object while reading: the file, not the program, is at fault.
        raise damaged(path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    finally:
        f.close()


def damaged(path: Path, what: str) -> ImpError:
    """The error for a store whose contents are not what impcli writes."""
    return ImpError(f"{path} is damaged ({what}); move it away to compute it afresh")


def _group(f: h5py.File, key: str) -> h5py.Group | None:
    """The group at `key`; None when there is none, it is hloc's soft link, or not a group."""
    if key not in f or _is_link(f, key):
        return None
    item = f.get(key)
    return item if isinstance(item, h5py.Group) else None


def _complete_group(f: h5py.File, key: str) -> h5py.Group | None:
    """The group at `key` when its write finished (COMPLETE is true), else None."""
    g = _group(f, key)
    return g if g is not None and _is_true(g.attrs.get(COMPLETE)) else None


def _is_true(value: Any) -> bool:
    # Exactly the flag we write: an edited file may hold an array there, whose truth is an error.
    return isinstance(value, (bool, np.bool_)) and bool(value)


def _array(path: Path, g: h5py.Group, name: str, rows: int | None = None, width: int | None = None,
           kinds: str = "fiu") -> np.ndarray:
    """Dataset `name` of group `g`, checked: numbers of a kind in `kinds`, finite, `rows` rows
    (when given) of `width` values (when given; None: one value per row)."""
    item = g.get(name)
    where = f"{g.name}/{name}"
    if not isinstance(item, h5py.Dataset):
        raise damaged(path, f"no dataset {where}")
    if item.dtype.kind not in kinds:
        raise damaged(path, f"{where} holds {item.dtype}, not numbers")
    value = item[()]
    shape_ok = value.ndim == (1 if width is None else 2) and (width is None or width < 0 or value.shape[1] == width)
    if not shape_ok or (rows is not None and value.shape[0] != rows):
        raise damaged(path, f"{where} has shape {value.shape}")
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise damaged(path, f"{where} holds NaN or infinite values")
    return value


def check_match_indices(matches: np.ndarray, counts: tuple[int, int], where: str) -> None:
    """ImpError unless every match indexes a keypoint of its two images (`counts`)."""
    for column, count in enumerate(counts):
        if len(matches) and (matches[:, column].min() < 0 or matches[:, column].max() >= count):
            raise ImpError(f"{where}: match indices of image {column} out of range of its {count} keypoints; "
                           "features.h5 and matches.h5 are damaged or from different runs")


StoreT = TypeVar("StoreT", bound="_H5Store")


class _H5Store:
    """One HDF5 file, opened for each operation and closed straight after.

    The file records the settings its contents were made with (`settings`, JSON); reusing it
    with other settings is an error rather than a silent mix of incompatible results.
    """

    kind = "store"

    def __init__(self, path: str | os.PathLike[str], settings: dict[str, Any]):
        self.path = Path(path)
        self.settings = json.loads(to_json(settings))
        self._check_or_set_settings()

    @classmethod
    def open(cls: type[StoreT], path: str | os.PathLike[str]) -> StoreT:
        """The store at `path` with the settings it was made with (to read, or to add to)."""
        path = Path(path)
        if not path.is_file():
            raise ImpError(f"{cls.kind} file not found: {path}")
        with _open_h5(path, "r") as f:
            kind, stored = f.attrs.get("format"), f.attrs.get("settings")
        if stored is None or kind != f"impcli-{cls.kind}":
            raise ImpError(f"{path} is not an impcli {cls.kind} file")
        return cls(path, json.loads(stored))

    def _open(self, mode: str) -> contextlib.AbstractContextManager[h5py.File]:
        return _open_h5(self.path, mode)

    @contextlib.contextmanager
    def _writing(self) -> Iterator[h5py.File]:
        with _signals_deferred(), self._open("a") as f:
            yield f
            f.flush()

    def _check_or_set_settings(self) -> None:
        if self.path.exists() and self.path.stat().st_size == 0:
            self.path.unlink()  # created, then killed before HDF5 wrote its header
        if self.path.exists():
            with self._open("r") as f:
                kind, stored, empty = f.attrs.get("format"), f.attrs.get("settings"), len(f) == 0
            if stored is not None and kind == f"impcli-{self.kind}":
                with self._open("r") as f:
                    layout = f.attrs.get("layout")
                if layout != LAYOUT:
                    raise ImpError(f"{self.path} was written by an older impcli (not in hloc's layout); "
                                   "delete it or use another output folder")
                _check_same_settings(self.path, json.loads(stored), self.settings)
                return
            # An empty file is what a kill during the very first write leaves: start it again.
            if not empty:
                raise ImpError(f"{self.path} exists but is not an impcli {self.kind} file; choose another output folder")
        with self._writing() as f:
            f.attrs["format"] = f"impcli-{self.kind}"
            f.attrs["version"] = __version__
            f.attrs["settings"] = to_json(self.settings)
            f.attrs["layout"] = LAYOUT

    def _is_complete(self, key: str) -> bool:
        with self._open("r") as f:
            # A soft link is hloc's name for another group: never this key's own result.
            return _complete_group(f, key) is not None

    def _replace_group(self, f: h5py.File, key: str) -> h5py.Group:
        """A fresh, empty group at `key` (an interrupted earlier write is dropped)."""
        if key in f:
            del f[key]
        return f.create_group(key)

    def _copy_group(self, source: "_H5Store", key: str, hloc_path: str) -> None:
        """Copy the complete group `key` of `source` (same kind, same settings) here, bit for bit.

        For merging the shards of a distributed run: a copy, not a read and a write, so that
        every dataset and attribute stays exactly as the shard wrote it. The one HDF5 copy call
        runs with signals held back, as every other write does.
        """
        if type(source) is not type(self) or source.settings != self.settings:
            raise ImpError(f"{source.path} was made with other settings than {self.path}; it cannot be merged")
        with _open_h5(source.path, "r") as src:
            if _complete_group(src, key) is None:
                raise ImpError(f"{source.path} has no complete {key}")
            with self._writing() as f:
                if key in f:
                    del f[key]
                f.copy(src[key], f, name=key)
                _link_for_hloc(f, hloc_path, key)


def _check_same_settings(path: Path, stored: dict[str, Any], wanted: dict[str, Any]) -> None:
    differing = [k for k in sorted(set(stored) | set(wanted)) if stored.get(k) != wanted.get(k)]
    if differing:
        key = differing[0]

        def shown(value: Any) -> str:
            return "default" if value is None else json.dumps(value)

        raise ImpError(
            f"{path} was made with other settings ({key}: {shown(stored.get(key))}, now {shown(wanted.get(key))}); "
            "use another output folder or delete the file"
        )


class FeatureStore(_H5Store):
    """features.h5: per image `keypoints` (N, 2), `descriptors` (D, N) as hloc's, `scores` (N,),
    `image_size` (width, height), in original pixels; attributes `name`, `image_size` and
    `complete`."""

    kind = "features"

    def __contains__(self, name: str) -> bool:
        return self._is_complete(escape_name(name))

    def write(self, name: str, features: Features) -> None:
        with self._writing() as f:
            g = self._replace_group(f, escape_name(name))
            g.create_dataset("keypoints", data=np.asarray(features.keypoints, np.float32).reshape(-1, 2))
            g.create_dataset("descriptors", data=np.asarray(features.descriptors, np.float32).T)
            g.create_dataset("scores", data=np.asarray(features.scores, np.float32).reshape(-1))
            g.create_dataset("image_size", data=np.asarray(features.image_size, np.int64))
            g.attrs["name"] = name
            g.attrs["image_size"] = np.asarray(features.image_size, np.int64)
            g.attrs[COMPLETE] = True
            _link_for_hloc(f, name, escape_name(name))

    def read(self, name: str) -> Features:
        """The features of image `name`, checked: shapes that fit, finite numbers."""
        with self._open("r") as f:
            g = _complete_group(f, escape_name(name))
            if g is None:
                raise ImpError(f"no features for {name} in {self.path}")
            keypoints = _array(self.path, g, "keypoints", width=2)
            count = len(keypoints)
            descriptors = _array(self.path, g, "descriptors", width=count if count else -1)
            if not count and descriptors.size:
                raise damaged(self.path, f"{g.name}/descriptors has shape {descriptors.shape} for 0 keypoints")
            return Features(
                keypoints=keypoints.astype(np.float32),
                scores=_array(self.path, g, "scores", rows=count).astype(np.float32),
                descriptors=descriptors.T.astype(np.float32),
                image_size=_image_size(self.path, g),
            )

    def copy_from(self, source: "FeatureStore", name: str) -> None:
        """Copy image `name` from another features file made with the same settings (a shard)."""
        self._copy_group(source, escape_name(name), name)

    def names(self) -> list[str]:
        """Names of the images whose features are complete (skipping hloc's soft links)."""
        with self._open("r") as f:
            groups = [g for g in (_complete_group(f, key) for key in f.keys()) if g is not None]
            return [_text_attr(self.path, g, "name") for g in groups]


_GEOMETRY = ("F", "E", "R", "t", "K0", "K1")
_JSON_ATTRS = ("iterations", "flags", "timing", "config")


class MatchStore(_H5Store):
    """matches.h5: per pair group `escaped(name0)/escaped(name1)` with `matches` (M, 2) int32
    indices into the features of name0 / name1, `scores` (M,), `inliers` (M,) uint8, and F, E,
    R, t, K0, K1 where known; hloc's `matches0` (N0,) and `matching_scores0` (N0,); attributes `name0`, `name1`, `num_matches`, `num_inliers`,
    `iterations`, `flags`, `timing`, `config` (JSON text) and, last, `complete`."""

    kind = "matches"

    def is_complete(self, name0: str, name1: str) -> bool:
        return self._is_complete(pair_key(name0, name1))

    def write(self, name0: str, name1: str, result: Any, K0: Any = None, K1: Any = None) -> None:
        """Store a MatchResult (and the intrinsics it was computed with)."""
        with self._writing() as f:
            g = self._replace_group(f, pair_key(name0, name1))
            g.create_dataset("matches", data=np.asarray(result.matches, np.int32).reshape(-1, 2))
            g.create_dataset("scores", data=np.asarray(result.scores, np.float32).reshape(-1))
            g.create_dataset("inliers", data=np.asarray(result.inliers, np.uint8).reshape(-1))
            matches0, scores0 = _hloc_matches(result)
            g.create_dataset("matches0", data=matches0)
            g.create_dataset("matching_scores0", data=scores0)
            values = {"F": result.F, "E": result.E, "R": result.R, "t": result.t, "K0": K0, "K1": K1}
            for key in _GEOMETRY:
                if values[key] is not None:
                    g.create_dataset(key, data=np.asarray(values[key], np.float64))
            g.attrs["name0"], g.attrs["name1"] = name0, name1
            g.attrs["num_matches"] = int(result.num_matches)
            g.attrs["num_inliers"] = int(result.num_inliers)
            for key in _JSON_ATTRS:
                value = getattr(result, key)
                g.attrs[key] = to_json(trace_to_dicts(value) if key == "iterations" else value)
            g.attrs[COMPLETE] = True
            _link_for_hloc(f, hloc_pair_name(name0, name1), pair_key(name0, name1))

    def read(self, name0: str, name1: str) -> dict[str, Any]:
        """The stored arrays and attributes of a pair; absent geometry is None."""
        with self._open("r") as f:
            g = _complete_group(f, pair_key(name0, name1))
            if g is None:
                raise ImpError(f"no matches for {name0} {name1} in {self.path}")
            matches = _array(self.path, g, "matches", width=2, kinds="iu").astype(np.int64)
            if len(matches) and matches.min() < 0:
                raise damaged(self.path, f"{g.name}/matches holds negative indices")
            out: dict[str, Any] = {
                "matches": matches,
                "scores": _array(self.path, g, "scores", rows=len(matches)),
                "inliers": _array(self.path, g, "inliers", rows=len(matches), kinds="biu").astype(bool),
            }
            for k in _GEOMETRY:
                out[k] = _geometry(self.path, g, k)
            for k in _JSON_ATTRS:
                out[k] = _json_attr(self.path, g, k)
            try:
                trace_from_dicts(out["iterations"])  # what a reader of the trace will do
            except (KeyError, TypeError, ValueError, OverflowError, AttributeError):
                raise damaged(self.path, f"{g.name} attribute iterations is not a trace") from None
            return out

    def copy_from(self, source: "MatchStore", name0: str, name1: str) -> None:
        """Copy pair (name0, name1) from another matches file made with the same settings (a shard)."""
        self._copy_group(source, pair_key(name0, name1), hloc_pair_name(name0, name1))

    def pairs(self) -> list[tuple[str, str]]:
        """The complete pairs, as (name0, name1)."""
        found: list[tuple[str, str]] = []
        with self._open("r") as f:
            for first in f.keys():
                outer = _group(f, first)
                for second in outer.keys() if outer is not None else ():
                    g = _complete_group(outer, second)
                    if g is not None:
                        found.append((_text_attr(self.path, g, "name0"), _text_attr(self.path, g, "name1")))
        return found


_GEOMETRY_SHAPES = {"F": (3, 3), "E": (3, 3), "R": (3, 3), "t": (3,), "K0": (3, 3), "K1": (3, 3)}


def _geometry(path: Path, g: h5py.Group, key: str) -> np.ndarray | None:
    """F, E, R, t, K0 or K1 of a pair, None when not stored; checked as `_array` does."""
    if key not in g:
        return None
    value = _array(path, g, key, width=None if key == "t" else 3).astype(np.float64)
    if value.shape != _GEOMETRY_SHAPES[key]:
        raise damaged(path, f"{g.name}/{key} has shape {value.shape}")
    return value


def _text_attr(path: Path, g: h5py.Group, key: str) -> str:
    value = g.attrs.get(key)
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str) or not value:
        raise damaged(path, f"{g.name} has no {key} attribute")
    return value


def _json_attr(path: Path, g: h5py.Group, key: str) -> Any:
    try:
        return json.loads(_text_attr(path, g, key))
    except ValueError:
        raise damaged(path, f"{g.name} attribute {key} is not JSON") from None


def _image_size(path: Path, g: h5py.Group) -> tuple[int, int]:
    value = np.asarray(g.attrs.get("image_size", ()))
    if value.shape != (2,) or value.dtype.kind not in "iu" or value.min() < 1:
        raise damaged(path, f"{g.name} attribute image_size is {value.tolist()!r}, not a width and a height")
    return int(value[0]), int(value[1])


def _hloc_matches(result: Any) -> tuple[np.ndarray, np.ndarray]:
    """hloc's `matches0` and `matching_scores0`: per keypoint of image 0 its match or -1."""
    count = len(result.keypoints0)
    matches = np.asarray(result.matches, np.int64).reshape(-1, 2)
    matches0 = np.full(count, -1, np.int32)
    scores0 = np.zeros(count, np.float32)
    matches0[matches[:, 0]] = matches[:, 1]
    scores0[matches[:, 0]] = np.asarray(result.scores, np.float32).reshape(-1)
    return matches0, scores0
