"""The batch engine on a Dask cluster: a local cluster of two worker processes gives the files a
one-process run gives (bit for bit), survives a worker killed mid-shard, and resumes after its
client is killed, without redoing the shards that finished."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("distributed")

from conftest import DATA  # noqa: E402
from impcli import ImpError  # noqa: E402
from impcli.batch import BatchCounts, MatchStore, run_batch  # noqa: E402
from impcli.cli.main import cli  # noqa: E402
from impcli.cluster import ClusterEngine, cluster_client, dashboard_link  # noqa: E402

IMAGES = ["0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg"]
#: Six real pairs, then a missing image and an image paired with itself (failures).
PAIRS = [(a, b) for i, a in enumerate(IMAGES) for b in IMAGES[i + 1:]] + [("0003.jpg", "gone.jpg"),
                                                                          ("0004.jpg", "0004.jpg")]
SHARD = 2  # pairs (and images) per task: several shards on two workers


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("scene")
    for name in IMAGES:
        shutil.copy(DATA / "sfm_fountain" / "images" / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def options(random_weights) -> dict:
    return {"weights": str(random_weights), "max_keypoints": 256, "resize": 320, "threads": 1,
            "match_threshold": 0.0}


@pytest.fixture(scope="module")
def reference(tmp_path_factory, scene, options) -> tuple[Path, BatchCounts]:
    """The one-process run of PAIRS."""
    out = tmp_path_factory.mktemp("reference")
    return out, run_batch(PAIRS, scene, out, options, json_dir=out / "json")


@pytest.fixture(scope="module")
def client():
    """A local cluster of two worker processes, one thread each (started once for the module)."""
    with cluster_client(workers=2, dashboard_address=":0") as client:
        yield client


def untimed(value: object) -> object:
    """A value with its timings (`timing`, `time_s`: different in any two runs) taken out;
    JSON text (the attributes iterations, flags, config) is compared as what it holds."""
    if isinstance(value, str) and value[:1] in "[{":
        value = json.loads(value)
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if k not in ("timing", "time_s")}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


def h5_contents(path: Path) -> dict[str, object]:
    """Every dataset (dtype, shape, bytes), soft link and attribute of an HDF5 file, by path;
    timings (which differ between any two runs) left out."""
    found: dict[str, object] = {}
    with h5py.File(path, "r") as f:
        found["/"] = {k: v for k, v in f.attrs.items()}

        def visit(name: str, link: object) -> None:
            if isinstance(link, h5py.SoftLink):
                found[name] = ("link", link.path)
                return
            obj = f[name]
            if isinstance(obj, h5py.Dataset):
                found[name] = (obj.dtype.str, obj.shape, obj[()].tobytes())
            else:
                found[name] = {k: untimed(v) for k, v in obj.attrs.items() if k != "timing"}

        f.visititems_links(visit)
    return found


def assert_same_output(out: Path, reference: Path) -> None:
    """features.h5, matches.h5 (every dataset bit for bit), failures.txt and the JSON results."""
    for name in ("features.h5", "matches.h5"):
        got, want = h5_contents(out / name), h5_contents(reference / name)
        assert sorted(got) == sorted(want), name
        for key in want:
            if isinstance(want[key], dict):
                assert set(got[key]) == set(want[key]), (name, key)
                for attr in want[key]:
                    a, b = got[key][attr], want[key][attr]
                    assert a == b if isinstance(b, (dict, list)) else np.array_equal(a, b), (name, key, attr)
            else:
                assert got[key] == want[key], (name, key)
    assert (out / "failures.txt").read_text() == (reference / "failures.txt").read_text()
    if (reference / "json").is_dir():
        for path in sorted((reference / "json").iterdir()):
            got, want = json.loads((out / "json" / path.name).read_text()), json.loads(path.read_text())
            assert untimed(got) == untimed(want), path.name


class Recorder:
    def __init__(self) -> None:
        self.started: list[tuple[str, int]] = []
        self.advanced: dict[str, int] = {}

    def start(self, stage: str, total: int) -> None:
        self.started.append((stage, total))
        self.advanced[stage] = 0

    def update(self, note: str) -> None:
        pass

    def advance(self) -> None:
        self.advanced[self.started[-1][0]] += 1


def test_two_workers_write_what_one_process_writes(tmp_path, scene, options, reference, client):
    out = tmp_path / "out"
    (out / "shards").mkdir(parents=True)
    # A finished shard of other settings (as another run would leave) must not stand in.
    foreign = MatchStore(out / "shards" / "matches-0123456789abcdef.h5", {"features": "superpoint"})
    progress = Recorder()
    counts = ClusterEngine(client, shard_size=SHARD).run_batch(PAIRS, scene, out, options, json_dir=out / "json",
                                                               progress=progress)
    assert counts == reference[1]
    assert progress.started == [("features", 5), ("matching", 8)]
    assert progress.advanced == {"features": 5, "matching": 8}
    assert_same_output(out, reference[0])
    assert sorted(p.name for p in (out / "shards").iterdir()) == [foreign.path.name]  # merged shards are gone

    again = ClusterEngine(client).run_batch(PAIRS, scene, out, options)
    assert (again.skipped, again.matched, again.failed, again.images_cached) == (6, 0, 2, 4)


def test_the_stages_one_at_a_time_as_imp_reconstruct_calls_them(tmp_path, scene, options, reference, client):
    engine, counts = ClusterEngine(client, shard_size=SHARD), BatchCounts()
    features = engine.extract(scene, PAIRS, tmp_path / "out", options, counts=counts)
    assert (counts.images, counts.images_failed) == (5, 1)
    engine.match(PAIRS, features, tmp_path / "out", options, images=scene, json_dir=tmp_path / "out" / "json",
                 counts=counts)
    assert counts == reference[1]
    assert_same_output(tmp_path / "out", reference[0])


CLIENT_THAT_DIES = textwrap.dedent("""
    import os, signal, sys
    from distributed import Client
    from impcli.cluster import ClusterEngine

    class DieOnFirstPair:
        # SIGKILL as soon as one shard of pairs has finished, before it is merged.
        stage = None
        def start(self, stage, total): self.stage = stage
        def update(self, note): pass
        def advance(self):
            if self.stage == "matching":
                os.kill(os.getpid(), signal.SIGKILL)

    scheduler, scene, out, options, pairs = sys.argv[1:]
    with Client(scheduler) as client:
        ClusterEngine(client, shard_size=2).run_batch(
            [line.split() for line in pairs.split(";")], scene, out, eval(options), progress=DieOnFirstPair())
""")


def test_a_rerun_after_the_client_is_killed_merges_finished_shards_and_redoes_nothing(
        tmp_path, scene, options, reference, client):
    out = tmp_path / "out"
    args = [client.scheduler.address, scene, out, repr(options), ";".join(" ".join(p) for p in PAIRS)]
    child = subprocess.run([sys.executable, "-c", CLIENT_THAT_DIES, *map(str, args)], capture_output=True, text=True,
                           timeout=300)
    assert child.returncode == -signal.SIGKILL, child.stderr
    left = [MatchStore.open(path) for path in sorted((out / "shards").glob("matches-*.h5"))]
    assert left, "the client died after a shard finished: its file is there, not merged"
    timings = {pair: shard.read(*pair)["timing"] for shard in left for pair in shard.pairs()}
    merged = MatchStore.open(out / "matches.h5").pairs() if (out / "matches.h5").exists() else []
    # The scheduler lets the dead client's tasks go, but a task already running finishes (and
    # writes its shard): wait until no worker runs anything before looking.
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (any(client.processing().values()) or any(
            client.run(lambda dask_worker: dask_worker.state.executing_count).values())):
        time.sleep(0.1)
    done_before = set(merged) | {pair for path in (out / "shards").glob("matches-*.h5")
                                 for pair in MatchStore.open(path).pairs()}

    counts = ClusterEngine(client, shard_size=SHARD).run_batch(PAIRS, scene, out, options)
    assert (counts.skipped, counts.matched + counts.failed) == (len(done_before), len(PAIRS) - len(done_before))
    store = MatchStore.open(out / "matches.h5")
    for pair, timing in timings.items():
        assert store.read(*pair)["timing"] == timing  # merged as the dead client's worker wrote it
    assert_same_output(out, _without_json(reference[0], tmp_path / "ref"))


def test_imp_batch_on_a_scheduler(tmp_path, scene, random_weights, reference, client):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in PAIRS[:2] + PAIRS[6:]))
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, [str(a) for a in [
        "batch", pairs, "--images", scene, "--out", out, "--scheduler", client.scheduler.address,
        "--shard-size", 3, "--weights", random_weights, "--max-keypoints", 256, "--resize", 320, "--threads", 1,
        "--match-threshold", 0, "--device", "cpu"]])
    assert result.exit_code == 2, result.output  # two pairs fail, as on one machine
    assert f"dask: {client.scheduler.address}, 2 workers (2 threads); dashboard: http" in result.stderr
    assert "pairs:  4 (2 matched, 0 already done, 2 failed)" in result.stdout
    assert "2 of 4 pairs failed" in result.stderr
    assert (out / "failures.txt").read_text() == (reference[0] / "failures.txt").read_text()
    got, want = h5_contents(out / "matches.h5"), h5_contents(reference[0] / "matches.h5")
    for pair in PAIRS[:2]:
        for dataset in ("matches", "scores", "inliers", "matches0", "matching_scores0", "F"):
            key = f"{pair[0]}/{pair[1]}/{dataset}"
            assert got[key] == want[key], key


def _without_json(folder: Path, copy: Path) -> Path:
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("json"))
    return copy


def _kill_on_first_match_shard(marker: Path):
    """A worker plugin: the first worker to start matching a shard dies (SIGKILL) in the middle
    of it, once the shard's temporary file exists. `marker` makes it happen once only."""
    import threading

    from distributed.diagnostics.plugin import WorkerPlugin

    class KillMidShard(WorkerPlugin):
        def transition(self, key, start, finish, **kwargs):
            if finish != "executing" or not str(key).startswith("imp-matches"):
                return
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            threading.Thread(target=self.die, daemon=True).start()

        def die(self):
            # A shard's temporary file is named with the process id of the worker writing it.
            mine = marker.parent / "out" / "shards"
            deadline = time.monotonic() + 30
            while not list(mine.glob(f".matches-*.{os.getpid()}.*.tmp")) and time.monotonic() < deadline:
                time.sleep(0.005)
            os.kill(os.getpid(), signal.SIGKILL)

    return KillMidShard()


def test_a_worker_killed_mid_shard_loses_only_that_shard(tmp_path, scene, options, reference, client):
    marker = tmp_path / "killed"
    client.register_plugin(_kill_on_first_match_shard(marker), name="kill-mid-shard")
    try:
        counts = ClusterEngine(client, shard_size=SHARD).run_batch(PAIRS, scene, tmp_path / "out", options,
                                                                   json_dir=tmp_path / "out" / "json")
    finally:
        client.unregister_worker_plugin("kill-mid-shard")
    killed = int(marker.read_text())
    assert killed not in client.run(os.getpid).values()  # gone (its nanny starts another)
    assert counts == reference[1]
    assert_same_output(tmp_path / "out", reference[0])
    assert not (tmp_path / "out" / "shards").exists()  # its half-written shard was removed at the end


def test_dashboard_link_and_an_unreachable_scheduler(client):
    assert dashboard_link(client).startswith("http://")
    with pytest.raises(ImpError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        with cluster_client("tcp://127.0.0.1:9", timeout_s=1):
            pass
