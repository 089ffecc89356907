"""Averaging weight files of fine-tunes of one model."""

from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner

from impcli import ImpError
from impcli.cli.main import cli
from impcli.models.imp import IMP, IMPConfig, load_model, load_weights, save_model
from impcli.training.average import average_models


def average(argv: list[str]):
    """`imp average ARGV`: the result, with .exit_code and .stderr."""
    return CliRunner().invoke(cli, ["average", *argv], catch_exceptions=False)


def _run(path, config: IMPConfig, seed: int, init: str = "start.pt") -> IMP:
    torch.manual_seed(seed)
    model = IMP(config)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_()
    save_model(model, path, {"train_config": {"init_weights": init}, "step": seed})
    return model


def test_average_is_the_mean_of_every_tensor(tmp_path) -> None:
    config = IMPConfig(num_blocks=1)
    runs = [_run(tmp_path / f"{i}.pt", config, seed=i) for i in range(3)]
    soup, meta = average_models([tmp_path / f"{i}.pt" for i in range(3)])
    for name, value in soup.state_dict().items():
        expected = sum(r.state_dict()[name] for r in runs) / 3
        assert torch.allclose(value, expected, atol=1e-6), name
    assert meta["average_of"] == [str(tmp_path / f"{i}.pt") for i in range(3)]
    assert [m["step"] for m in meta["ingredients"]] == [0, 1, 2]


def test_average_command_writes_a_loadable_file(tmp_path) -> None:
    config = IMPConfig(num_blocks=1)
    a = _run(tmp_path / "a.pt", config, seed=0)
    _run(tmp_path / "b.pt", config, seed=1)
    assert average([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "soup.pt")]).exit_code == 0
    soup = load_model(tmp_path / "soup.pt")
    assert soup.config == a.config
    assert len(load_weights(tmp_path / "soup.pt")[1]["ingredients"]) == 2
    # The same file twice averages to itself.
    assert average([str(tmp_path / "a.pt"), str(tmp_path / "a.pt"), "--out", str(tmp_path / "same.pt")]).exit_code == 0
    same = load_model(tmp_path / "same.pt").state_dict()
    assert all(torch.allclose(v, a.state_dict()[k]) for k, v in same.items())


def test_average_refuses_runs_of_different_networks_or_starts(tmp_path) -> None:
    _run(tmp_path / "a.pt", IMPConfig(num_blocks=1), seed=0)
    _run(tmp_path / "b.pt", IMPConfig(num_blocks=2), seed=1)
    _run(tmp_path / "c.pt", IMPConfig(num_blocks=1), seed=2, init="other.pt")
    with pytest.raises(ImpError, match="different network"):
        average_models([tmp_path / "a.pt", tmp_path / "b.pt"])
    with pytest.raises(ImpError, match="different weights"):
        average_models([tmp_path / "a.pt", tmp_path / "c.pt"])
    soup, _ = average_models([tmp_path / "a.pt", tmp_path / "c.pt"], allow_different_init=True)
    assert soup.config.num_blocks == 1
    with pytest.raises(ImpError, match="at least two"):
        average_models([tmp_path / "a.pt"])

    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    result = average([str(tmp_path / "a.pt"), str(tmp_path / "bad.pt"), "--out", str(tmp_path / "x.pt")])
    err = result.stderr
    assert result.exit_code == 1 and err.startswith("Error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.pt").exists()


def test_average_reads_each_file_once(tmp_path, monkeypatch) -> None:
    # Soups of large checkpoints: reading each twice (network, then metadata) doubled the I/O.
    config = IMPConfig(num_blocks=1)
    for i in range(3):
        _run(tmp_path / f"{i}.pt", config, seed=i)
    reads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda path, *a, **k: reads.append(str(path)) or real_load(path, *a, **k))
    average_models([tmp_path / f"{i}.pt" for i in range(3)])
    assert sorted(reads) == sorted(str(tmp_path / f"{i}.pt") for i in range(3))


def test_the_metadata_of_a_corrupt_file_is_a_clear_error(tmp_path) -> None:
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ImpError, match="cannot read matcher weights"):
        load_weights(tmp_path / "bad.pt")
