"""Concurrent use of one output folder, with real processes.

- Two `imp batch` commands on one OUTDIR: the second exits at once with one line naming the
  first, which then finishes its work untouched.
- A reader of features.h5 while another process writes it sees a valid file every time:
  each write opens, writes one group, flushes and closes, and HDF5's file lock makes a
  reader wait for the close (`batch.stores`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from conftest import FAST_OPTIONS
from impcli.batch import FeatureStore, MatchStore
from impcli.batch.lock import LOCK_FILE

SRC = str(Path(__file__).parents[1] / "src")


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = SRC + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _imp(*args) -> list[str]:
    return [sys.executable, "-m", "impcli", *[str(a) for a in args]]


def _wait_for_lock(out: Path, pid: int, timeout: float = 120.0) -> None:
    """Until process `pid` holds OUTDIR's lock (it writes its id into the lock file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lock = out / LOCK_FILE
        if lock.exists() and lock.read_text().strip() == str(pid):
            return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} never took the lock of {out}")


def test_a_second_imp_batch_process_is_refused_with_one_line(tmp_path, texture_dir, random_weights):
    names = sorted(p.name for p in texture_dir.glob("*.jpg"))[:3]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names for b in names if a < b))
    out = tmp_path / "out"
    args = ["batch", pairs, "--images", texture_dir, "--out", out, "--weights", random_weights, "-q", *FAST_OPTIONS]
    first = subprocess.Popen(_imp(*args), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_lock(out, first.pid)
        # Stopped while it holds the folder: the two runs overlap for certain.
        os.kill(first.pid, signal.SIGSTOP)
        second = subprocess.run(_imp(*args), env=_env(), capture_output=True, text=True, timeout=300)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 1 and len(lines) == 1, second.stderr
        assert lines[0].startswith("Error: ") and f"in use by another batch (process {first.pid})" in lines[0]
        os.kill(first.pid, signal.SIGCONT)
        _, errors = first.communicate(timeout=300)
        assert first.returncode == 0, errors
    finally:
        if first.poll() is None:
            os.kill(first.pid, signal.SIGCONT)
            first.kill()
            first.wait(timeout=30)
    assert len(MatchStore.open(out / "matches.h5").pairs()) == 3  # the first run's work is whole


WRITER = """
import sys
import numpy as np
from impcli.batch import FeatureStore
from impcli.features.base import Features

store = FeatureStore(sys.argv[1], {"features": "rootsift"})
print("ready", flush=True)
for i in range(int(sys.argv[2])):
    n = 50 + i % 7
    rng = np.random.default_rng(i)
    store.write(f"im{i:04d}.jpg", Features(rng.uniform(0, 99, (n, 2)).astype(np.float32),
                                           np.full(n, i / 1000, np.float32),
                                           np.full((n, 128), i, np.float32), (100, 80)))
"""


def test_a_reader_during_writes_sees_a_valid_file(tmp_path):
    path = tmp_path / "features.h5"
    writes = 150
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(writes)], env=_env(),
                              stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        reads = 0
        while True:
            done = writer.poll() is not None
            store = FeatureStore.open(path)
            for name in store.names():
                features = store.read(name)
                i = int(name[2:6])
                # Each image whole: its own count, its own values, never a mix of two writes.
                assert len(features) == 50 + i % 7 and features.descriptors.shape == (50 + i % 7, 128)
                assert np.all(features.descriptors == i) and np.all(features.scores == np.float32(i / 1000))
                reads += 1
            if done:
                break
        assert writer.returncode == 0
    finally:
        if writer.poll() is None:
            writer.kill()
            writer.wait(timeout=30)
    assert len(FeatureStore.open(path).names()) == writes and reads >= writes
