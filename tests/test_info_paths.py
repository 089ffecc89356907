"""imp info shows paths inside the working directory relative to it; --json keeps them absolute."""

from __future__ import annotations

import json

from click.testing import CliRunner

from impcli.cli.main import cli


def test_info_shows_paths_in_the_working_directory_relative_to_it(random_weights, tmp_path, monkeypatch):
    local = tmp_path / "w" / "imp_rootsift.pt"
    local.parent.mkdir()
    local.write_bytes(random_weights.read_bytes())
    monkeypatch.setenv("IMPCLI_MATCHER_WEIGHTS", str(local))
    monkeypatch.chdir(tmp_path)
    table = CliRunner().invoke(cli, ["info"], catch_exceptions=False).stdout
    line = next(row for row in table.splitlines() if "matcher (rootsift)" in row)
    assert line.split()[-1] == "w/imp_rootsift.pt"
    report = json.loads(CliRunner().invoke(cli, ["info", "--json"], catch_exceptions=False).stdout)
    assert report["weights"]["matcher (rootsift)"] == str(local.resolve())
