"""A short soak of `imp batch`: killed with SIGKILL at random moments, resumed each time, and
at the end features.h5, matches.h5 and failures.txt equal an uninterrupted run's (timings
aside). A few pairs and a few kills, so that it stays in the default suite (marker `soak`;
`-m "not soak"` leaves it out).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import FAST_OPTIONS

SRC = str(Path(__file__).parents[1] / "src")

#: Attributes that differ between two identical runs: the timings, and the time of each block.
VOLATILE_ATTRS = {"timing"}


def _without_times(value):
    if isinstance(value, str) and value.startswith("[{"):
        trace = json.loads(value)
        return [{k: v for k, v in entry.items() if k != "time_s"} for entry in trace]
    return value


def h5_contents(path: Path) -> dict[str, object]:
    """Everything in an HDF5 file by path: data (as bytes, with dtype and shape), attributes,
    soft links by target; the volatile attributes left out."""
    out: dict[str, object] = {}

    def attrs(obj) -> dict:
        return {k: np.asarray(v).tobytes() if isinstance(v, np.ndarray) else _without_times(v)
                for k, v in obj.attrs.items() if k not in VOLATILE_ATTRS}

    with h5py.File(path, "r") as f:
        out["/"] = attrs(f)

        def visit(name: str, link) -> None:
            if isinstance(link, h5py.SoftLink):
                out[name] = ("link", link.path)
                return
            obj = f[name]
            if isinstance(obj, h5py.Dataset):
                out[name] = ("data", obj.dtype.str, obj.shape, obj[()].tobytes(), attrs(obj))
            else:
                out[name] = ("group", attrs(obj))

        f.visititems_links(visit)
    return out


def run_batch(args: list[str], kill_after: float | None = None) -> int | None:
    """Run `imp batch` as its own process; SIGKILL it after `kill_after` seconds if still running.
    Returns its exit status, or None when it was killed."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    child = subprocess.Popen([sys.executable, "-m", "impcli", "batch", *args], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        child.wait(timeout=kill_after if kill_after is not None else 600)
        return child.returncode
    except subprocess.TimeoutExpired:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        return None
    finally:
        if child.stderr:
            child.stderr.close()


def outputs(out: Path) -> tuple:
    return (h5_contents(out / "features.h5"), h5_contents(out / "matches.h5"),
            (out / "failures.txt").read_text(encoding="utf-8") if (out / "failures.txt").exists() else None)


@pytest.mark.soak
def test_killed_and_resumed_batch_equals_an_uninterrupted_one(tmp_path, texture_dir, random_weights):
    images = tmp_path / "images"
    shutil.copytree(texture_dir, images)
    (images / "corrupt.jpg").write_bytes(b"\xff\xd8 not a jpeg" * 40)
    names = sorted(p.name for p in texture_dir.glob("*.jpg"))[:4]
    lines = [f"{a} {b}" for a in names for b in names if a < b]  # 6 pairs
    lines += [f"{names[0]} corrupt.jpg", f"{names[1]} missing.jpg"]  # 2 that fail
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("\n".join(lines) + "\n")

    def args(out: Path) -> list[str]:
        return [str(pairs), "--images", str(images), "--out", str(out), "--weights", str(random_weights),
                "--quiet", *FAST_OPTIONS]

    start = time.monotonic()
    assert run_batch(args(tmp_path / "reference")) == 2  # 2 of 8 pairs fail
    duration = time.monotonic() - start

    rng = np.random.default_rng(40)
    killed = 0
    soaked = tmp_path / "soaked"
    for _ in range(4):
        if run_batch(args(soaked), kill_after=float(rng.uniform(0.2, 1.0)) * duration) is None:
            killed += 1
    assert run_batch(args(soaked)) == 2
    assert killed >= 2, "the kills came too late to interrupt anything"
    reference, resumed = outputs(tmp_path / "reference"), outputs(soaked)
    for label, a, b in zip(("features.h5", "matches.h5", "failures.txt"), reference, resumed):
        assert a == b, f"{label} differs from the uninterrupted run's"
    assert not [p for p in soaked.iterdir() if p.name.endswith(".tmp")]
