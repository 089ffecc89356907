"""MatcherOptions is the one source of matcher options: the CLI is built from it, Matcher takes it."""

from __future__ import annotations

from dataclasses import fields

import click
import pytest

from impcli import ImpError
from impcli.cli.batch import batch
from impcli.cli.eval import eval_command
from impcli.cli.match import match
from impcli.cli.train import train_command
from impcli.features import EXTRACTORS
from impcli.models.imp import IMP, IMPConfig
from impcli.pipeline.matcher import Matcher
from impcli.pipeline.options import MatcherOptions

FIELDS = {f.name: f for f in fields(MatcherOptions)}


def _params(command: click.Command) -> dict[str, click.Parameter]:
    return {p.name: p for p in command.params if p.name}


def _parse(command: click.Command, args: list[str]) -> dict:
    with command.make_context(command.name or "imp", args) as ctx:
        return ctx.params


@pytest.mark.parametrize("command", [match, batch], ids=["match", "batch"])
def test_every_field_is_an_option_and_every_option_a_field(command: click.Command) -> None:
    params = _params(command)
    own = {"image0", "image1", "out", "as_json", "k0", "k1", "focal", "viz", "quiet", "help",
           "pairs_file", "images_dir", "out_dir", "json_dir", "colmap",
           "workers", "scheduler", "shard_size"}  # imp batch's cluster options (impcli.cluster)
    matcher_params = set(params) - own
    assert matcher_params == set(FIELDS), "every MatcherOptions field needs a CLI option, and only those"
    for name, param in params.items():
        if name in FIELDS:
            assert param.help, f"--{name} has no help text"
            assert param.default == FIELDS[name].metadata["cli_default"]


def test_cli_defaults_give_the_api_defaults() -> None:
    values = _parse(match, ["a.jpg", "b.jpg"])
    from_cli = MatcherOptions(**{k: v for k, v in values.items() if k in FIELDS})
    api = MatcherOptions()
    # The command line picks the device itself; everything else is the API's default.
    assert from_cli.device == "auto"
    assert from_cli.replace(device=api.device) == api


def test_flags_reach_their_fields() -> None:
    values = _parse(match, ["a.jpg", "b.jpg", "--no-early-stop", "--no-pose-guided", "--pooling",
                            "--mode", "eimp", "--resize", "0", "--min-stop-inliers", "0", "--guide-with", "last"])
    options = MatcherOptions(**{k: v for k, v in values.items() if k in FIELDS})
    assert options.early_stop is False and options.pose_guided is False
    assert options.pooling is True and options.mode == "eimp"
    assert options.resize is None  # 0 keeps the original size
    assert (options.min_stop_inliers, options.guide_with) == (0, "last")
    assert _parse(match, ["a", "b", "--no-pooling"])["pooling"] is False
    assert _parse(match, ["a", "b"])["pooling"] is None


def test_ranges_and_choices_are_enforced_on_both_sides() -> None:
    for args in (["--min-stop-inliers", "-1"], ["--mode", "fast"], ["--match-threshold", "1.5"],
                 ["--ransac-threshold", "0"]):
        with pytest.raises(click.BadParameter):
            _parse(match, ["a", "b", *args])
    for kwargs in ({"min_stop_inliers": -1}, {"mode": "fast"}, {"match_threshold": 1.5}, {"ransac_threshold": 0.0}):
        with pytest.raises(ImpError, match=next(iter(kwargs))):
            MatcherOptions(**kwargs)


def test_feature_choices_come_from_the_registry() -> None:
    for command in (match, batch, eval_command, train_command):
        assert tuple(_params(command)["features"].type.choices) == EXTRACTORS


def test_eval_takes_a_subset_with_its_own_device_default() -> None:
    params = _params(eval_command)
    assert {"features", "max_keypoints", "resize", "device", "weights"} <= set(params)
    assert "mode" not in params  # methods choose the mode
    assert params["device"].default == "cpu"


def test_matcher_takes_options_or_keywords() -> None:
    model = IMP(IMPConfig(num_blocks=2))
    options = MatcherOptions(mode="eimp", max_keypoints=300)
    assert Matcher(options, model=model).options == options
    assert Matcher(model=model, mode="eimp", max_keypoints=300).options == options
    # Keywords change a copy; the caller's options are left alone.
    changed = Matcher(options, model=model, max_keypoints=100).options
    assert changed.max_keypoints == 100 and options.max_keypoints == 300
    with pytest.raises(ImpError, match="MatcherOptions"):
        Matcher("rootsift", model=model)  # type: ignore[arg-type]
    with pytest.raises(ImpError, match="unknown matcher option"):
        Matcher(options, model=model, erly_stop=False)


def test_where_weights_come_from_is_not_a_recorded_setting() -> None:
    recorded = MatcherOptions(weights="w.pt", feature_weights="sp.pth").to_dict()
    assert "weights" not in recorded and "feature_weights" not in recorded
    assert set(recorded) == set(FIELDS) - {"weights", "feature_weights"}


@pytest.mark.parametrize("name", ["early_stop", "colour", "pooling"])
def test_switches_take_true_or_false_only(name: str) -> None:
    MatcherOptions(**{name: True})
    MatcherOptions(**{name: False})
    with pytest.raises(ImpError, match=f"{name} must be true or false, not 'red'"):
        MatcherOptions(**{name: "red"})
    with pytest.raises(ImpError, match="must be true or false"):
        MatcherOptions(**{name: 1})
