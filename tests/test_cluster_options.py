"""The cluster options of `imp batch` / `imp reconstruct`, and what happens without Dask: these
need no cluster (and no Dask installed), so they run everywhere."""

from __future__ import annotations

import sys

import pytest
from click.testing import CliRunner

from conftest import DATA
from impcli import ImpError
from impcli.cli.main import cli
from impcli.cluster import ClusterEngine, cluster_client, require_distributed


def run(args: list):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture()
def batch_args(tmp_path) -> list:
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("herzjesu_0.jpg herzjesu_1.jpg\n")
    return ["batch", pairs, "--images", DATA, "--out", tmp_path / "out"]


@pytest.fixture()
def no_dask(monkeypatch):
    """As if Dask were not installed: importing distributed fails."""
    monkeypatch.setitem(sys.modules, "distributed", None)


@pytest.mark.parametrize("extra, message", [
    (["--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "give --scheduler or --workers, not both"),
    (["--shard-size", "8"], "--shard-size needs --scheduler or --workers"),
])
def test_cluster_options_that_do_not_fit_are_one_error_line(batch_args, extra, message):
    result = run(batch_args + extra)
    assert result.exit_code == 1
    assert result.stderr.strip() == f"Error: {message}"


def test_without_dask_the_cluster_options_say_what_to_install(batch_args, no_dask):
    result = run(batch_args + ["--workers", "2"])
    assert result.exit_code == 1
    assert result.stderr.strip() == ("Error: running on a cluster needs Dask's distributed scheduler: "
                                     "pip install 'impcli[cluster]' (dask[distributed])")
    with pytest.raises(ImpError, match="impcli\\[cluster\\]"):
        require_distributed()


def test_both_commands_have_the_cluster_options():
    for command in ("batch", "reconstruct"):
        result = run([command, "--help"])
        assert "--scheduler tcp://HOST:8786" in result.output and "--workers N" in result.output


def test_the_library_checks_its_arguments_before_reaching_a_cluster():
    with pytest.raises(ImpError, match="either a scheduler address or a number of local workers"):
        with cluster_client():
            pass
    with pytest.raises(ImpError, match="at least 1"):
        with cluster_client(workers=0):
            pass
    with pytest.raises(ImpError, match="shard size must be at least 1"):
        ClusterEngine(object(), shard_size=0)  # type: ignore[arg-type]


class _Scheduler:
    """A stand-in client whose scheduler reports these workers."""

    def __init__(self, *workers: dict):
        self.workers = {f"tcp://w{i}": w for i, w in enumerate(workers)}

    def scheduler_info(self) -> dict:
        return {"workers": self.workers, "services": {}}


def test_gpu_tasks_only_where_every_worker_declares_a_gpu():
    from impcli.cluster.connect import dashboard_link, worker_summary

    gpu = {"nthreads": 1, "resources": {"GPU": 1}}
    assert worker_summary(_Scheduler(gpu, {**gpu, "nthreads": 2})) == (2, 3, True)
    assert worker_summary(_Scheduler(gpu, {"nthreads": 4, "resources": {}})) == (2, 5, False)
    assert worker_summary(_Scheduler()) == (0, 0, False)
    assert dashboard_link(_Scheduler(gpu)) is None  # no bokeh, no dashboard


def test_a_worker_with_another_matcher_refuses_to_work():
    from impcli.cluster.tasks import _check_settings

    _check_settings("matches", {"mode": "imp", "weights": "/w.pt"}, {"mode": "imp", "weights": "/w.pt"})
    with pytest.raises(ImpError, match="its matches settings differ from the client's \\(weights: '/other.pt', "
                                       "client '/w.pt'\\); every worker needs the same impcli and weights"):
        _check_settings("matches", {"mode": "imp", "weights": "/other.pt"}, {"mode": "imp", "weights": "/w.pt"})
