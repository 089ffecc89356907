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
from ..pipeline.trace import trace_to_dicts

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
            if "lock" in str(exc).lower():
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
    finally:
        f.close()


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
            return key in f and not _is_link(f, key) and bool(f[key].attrs.get(COMPLETE, False))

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
            if key not in src or _is_link(src, key) or not src[key].attrs.get(COMPLETE, False):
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
        key = escape_name(name)
        with self._open("r") as f:
            if key not in f or not f[key].attrs.get(COMPLETE, False):
                raise ImpError(f"no features for {name} in {self.path}")
            g = f[key]
            width, height = (int(v) for v in g.attrs["image_size"])
            return Features(
                keypoints=g["keypoints"][()],
                scores=g["scores"][()],
                descriptors=g["descriptors"][()].T,
                image_size=(width, height),
            )

    def copy_from(self, source: "FeatureStore", name: str) -> None:
        """Copy image `name` from another features file made with the same settings (a shard)."""
        self._copy_group(source, escape_name(name), name)

    def names(self) -> list[str]:
        """Names of the images whose features are complete."""
        with self._open("r") as f:
            # dict.fromkeys: hloc's soft links reach some groups twice.
            return list(dict.fromkeys(str(g.attrs["name"]) for g in f.values() if g.attrs.get(COMPLETE, False)))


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
        key = pair_key(name0, name1)
        with self._open("r") as f:
            if key not in f or _is_link(f, key) or not f[key].attrs.get(COMPLETE, False):
                raise ImpError(f"no matches for {name0} {name1} in {self.path}")
            g = f[key]
            out: dict[str, Any] = {
                "matches": g["matches"][()].astype(np.int64).reshape(-1, 2),
                "scores": g["scores"][()],
                "inliers": g["inliers"][()].astype(bool),
            }
            for k in _GEOMETRY:
                out[k] = g[k][()] if k in g else None
            for k in _JSON_ATTRS:
                out[k] = json.loads(g.attrs[k])
            return out

    def copy_from(self, source: "MatchStore", name0: str, name1: str) -> None:
        """Copy pair (name0, name1) from another matches file made with the same settings (a shard)."""
        self._copy_group(source, pair_key(name0, name1), hloc_pair_name(name0, name1))

    def pairs(self) -> list[tuple[str, str]]:
        """The complete pairs, as (name0, name1)."""
        found: list[tuple[str, str]] = []
        with self._open("r") as f:
            for first in f.values():
                for g in first.values():
                    if g.attrs.get(COMPLETE, False):
                        found.append((str(g.attrs["name0"]), str(g.attrs["name1"])))
        return list(dict.fromkeys(found))  # hloc's soft links reach some groups twice


def _hloc_matches(result: Any) -> tuple[np.ndarray, np.ndarray]:
    """hloc's `matches0` and `matching_scores0`: per keypoint of image 0 its match or -1."""
    count = len(result.keypoints0)
    matches = np.asarray(result.matches, np.int64).reshape(-1, 2)
    matches0 = np.full(count, -1, np.int32)
    scores0 = np.zeros(count, np.float32)
    matches0[matches[:, 0]] = matches[:, 1]
    scores0[matches[:, 0]] = np.asarray(result.scores, np.float32).reshape(-1)
    return matches0, scores0
