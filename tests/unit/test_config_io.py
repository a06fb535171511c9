"""The typed config loader (rap_model.config_io): Literal choices, keyed component errors and each
package's own error class."""

from __future__ import annotations

import sys
import subprocess
from dataclasses import dataclass, field
from typing import Literal

import pytest

from curate.config import build_config, parse_assignments
from curate.errors import CurateConfigError, CurationError
from rap_model.config_io import ConfigError, build, check, check_choices, errors_as
from train.errors import TrainConfigError

Colour = Literal["red", "green"]


class PartError(ConfigError):
    pass


@dataclass
class Part:
    colour: Colour = "red"
    shade: Colour | None = None
    count: Literal[1, 2] = 1
    size: float = 1.0

    def __post_init__(self):
        check_choices(self, PartError)
        check(self.size > 0, "size", f"must be positive, got {self.size}", PartError)


@dataclass
class Whole:
    part: Part = field(default_factory=Part)
    parts: list[Part] = field(default_factory=list)


def test_a_literal_takes_one_of_its_choices_by_value_and_type():
    whole = build(Whole, {"part": {"colour": "green", "shade": None, "count": 2}})
    assert whole.part == Part("green", None, 2)
    assert build(Whole, {"part": {"shade": "red"}}).part.shade == "red"
    with pytest.raises(ConfigError) as error:
        build(Whole, {"part": {"colour": "blue"}})
    assert str(error.value) == "config key part.colour: must be one of red, green, got 'blue'"
    with pytest.raises(ConfigError, match=r"^config key parts\[1\]\.shade: must be one of red, green, got 3$"):
        build(Whole, {"parts": [{}, {"shade": 3}]})
    with pytest.raises(ConfigError, match=r"^config key part.count: must be one of 1, 2, got True$"):
        build(Whole, {"part": {"count": True}})  # True == 1 in Python, not in a config


def test_a_components_own_check_is_prefixed_and_keeps_its_class():
    with pytest.raises(PartError) as error:
        build(Whole, {"parts": [{"size": -1}]})
    assert str(error.value) == "config key parts[0].size: must be positive, got -1.0"
    with pytest.raises(PartError, match="^config key colour: must be one of red, green, got 'blue'$"):
        Part(colour="blue")  # made in code: the same check


def test_errors_as_gives_a_package_its_own_class():
    with pytest.raises(TrainConfigError, match="^config key part.size: expected a number"):
        with errors_as(TrainConfigError):
            build(Whole, {"part": {"size": "big"}})
    with pytest.raises(ZeroDivisionError):  # anything else is no config error
        with errors_as(TrainConfigError):
            1 / 0


def test_config_errors_are_no_curation_errors_but_curates_are():
    assert not issubclass(ConfigError, CurationError) and issubclass(ConfigError, ValueError)
    assert issubclass(TrainConfigError, ConfigError) and not issubclass(TrainConfigError, CurationError)
    with pytest.raises(CurateConfigError) as error:
        build_config("kitti", "scan", ("--set", parse_assignments(["deskew.mode=sideways"])))
    assert isinstance(error.value, CurationError)
    assert str(error.value) == "--set: config key deskew.mode: must be one of auto, on, off, got 'sideways'"
    with pytest.raises(CurateConfigError, match="^command line: config key recording.source: must be one of kitti, "
                                                "folder, rosbag, mcap, .*, got 'zip'$"):
        build_config("kitti", "scan", ("command line", {"recording": {"source": "zip"}}))
    with pytest.raises(CurateConfigError, match="expected key=value"):
        parse_assignments(["search.d_max"])


def test_importing_rap_model_and_its_config_loader_stays_light():
    code = ("import sys, rap_model, rap_model.config_io, rap_model.features; "
            "sys.exit(sorted(m for m in ('yaml', 'torch') if m in sys.modules) or None)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_values_follow_yaml_1_2():
    """`deskew.mode=off` stays a string and `optim.matrix_lr=5e-4` is a number (YAML 1.1 has them the other way)."""
    from rap_model.config_io import apply_overrides, load_yaml

    assert load_yaml("a: off\nb: yes\nc: true\nd: 5e-4\ne: 1.5e3\nf: 12\ng: v1.2") == {
        "a": "off", "b": "yes", "c": True, "d": 5e-4, "e": 1500.0, "f": 12, "g": "v1.2"}
    assert apply_overrides({}, ["optim.matrix_lr=5e-4", "deskew.mode=off"]) == {
        "optim": {"matrix_lr": 5e-4}, "deskew": {"mode": "off"}}
