"""The one configuration schema: defaults, validation, YAML layouts, overrides."""

import pytest
import yaml
from pydantic import ValidationError

from hd2reg_ros.config import Config, flatten, load_config


def test_defaults_flatten_to_dotted_names():
    flat = flatten(Config())
    assert flat["fpfh.voxel_size"] == 0.5
    assert flat["odometry.step"] == 1
    assert all("." in k for k in flat)


def test_unknown_and_invalid_keys_are_rejected(tmp_path):
    with pytest.raises(ValidationError, match="voxel"):
        Config.model_validate({"fpfh": {"voxel": 1.0}})
    with pytest.raises(ValidationError):
        Config.model_validate({"preprocess": {"min_range": 50.0, "max_range": 10.0}})
    with pytest.raises(ValidationError):
        Config.model_validate({"odometry": {"step": 0}})
    with pytest.raises(KeyError):
        Config().with_overrides({"odometry.nope": 1})


def test_yaml_plain_and_ros_layouts(tmp_path):
    plain = tmp_path / "plain.yaml"
    plain.write_text(yaml.safe_dump({"fpfh": {"voxel_size": 0.7}, "odometry": {"step": 3}}))
    ros = tmp_path / "ros.yaml"
    ros.write_text(yaml.safe_dump({"register_node": {"ros__parameters": {"fpfh": {"voxel_size": 0.7}}}}))
    assert load_config(plain).fpfh.voxel_size == 0.7
    assert load_config(plain).odometry.step == 3
    assert load_config(ros).fpfh.voxel_size == 0.7
    assert load_config(None) == Config()


def test_overrides_are_validated():
    c = Config().with_overrides({"odometry.step": 5})
    assert c.odometry.step == 5
    with pytest.raises(ValidationError):
        Config().with_overrides({"odometry.step": -1})


def test_shipped_yaml_matches_the_schema():
    from pathlib import Path

    from hd2reg_ros.config import load_train_config

    for path in (Path(__file__).resolve().parents[1] / "config").glob("*.yaml"):
        # unknown keys or bad values raise
        (load_train_config if path.name.startswith("train") else load_config)(path)
    assert load_config(Path(__file__).resolve().parents[1] / "config" / "register_node.yaml") == Config()


def test_training_data_and_cli_choices_are_the_synthetic_presets():
    from typing import get_args

    from hd2reg_ros.cli import build_parser
    from hd2reg_ros.config import DataSection
    from hd2reg_ros.data.synthetic.scene import STYLES
    from hd2reg_ros.data.synthetic.sensor import SENSORS

    fields = DataSection.model_fields
    assert set(get_args(get_args(fields["sensors"].annotation)[0])) == set(SENSORS)
    assert set(get_args(get_args(fields["styles"].annotation)[0])) == set(STYLES)
    synth = build_parser()._subparsers._group_actions[0].choices["synth"]
    style = next(a for a in synth._actions if a.dest == "style")
    assert set(style.choices) == set(STYLES)
