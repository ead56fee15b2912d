"""The training configuration: one model default whichever way a run is configured, one loss schema with one
default per value, and a detector policy named for what it reads."""

from __future__ import annotations

import inspect

import pytest
from pydantic import ValidationError

from hd2reg_ros.config import LossSection, ModelConfig, TrainConfig, load_train_config
from hd2reg_ros.model import losses
from hd2reg_ros.model.losses import LossConfig
from hd2reg_ros.train.trainer import Trainer, detector_weight


def test_every_way_to_get_the_default_model_gives_the_lidar_preset(tmp_path) -> None:
    """``hd2reg train`` without --config, a YAML without ``model:`` and an empty ``model:`` agree."""
    empty = tmp_path / "empty.yaml"
    empty.write_text("", encoding="utf-8")
    no_model = tmp_path / "no_model.yaml"
    no_model.write_text("optim:\n  max_steps: 10\n", encoding="utf-8")
    lidar = ModelConfig.lidar()
    assert TrainConfig().model == lidar
    assert load_train_config(None).model == lidar
    assert load_train_config(empty).model == lidar
    assert load_train_config(no_model).model == lidar
    assert TrainConfig.model_validate({}).model == lidar
    assert ModelConfig() == lidar and lidar.norm == "cloud_instance"
    assert ModelConfig.indoor().norm == "instance"  # the reference's stacked-pair norm stays the indoor preset's


def test_stored_model_configurations_load_unchanged() -> None:
    """Checkpoints store the full model configuration, so the new default norm cannot change a stored model."""
    stored = ModelConfig.lidar(norm="instance", neighbor_limits=[30, 30, 30, 30]).model_dump()
    assert set(stored) == set(ModelConfig.model_fields)
    assert ModelConfig.model_validate(stored).norm == "instance"


def test_the_trainer_resolves_the_loss_in_the_one_place(tmp_path) -> None:
    config = TrainConfig.model_validate({"model": ModelConfig.indoor().model_dump(), "loss": {"w_high": 0.5}})
    trainer = Trainer(config, tmp_path / "run", device="cpu", progress=False)
    assert trainer.loss_config == LossConfig.resolve(config.loss, "indoor", 0.025)
    assert trainer.loss_config.max_points == 256 and trainer.loss_config.w_high == 0.5
    lidar = Trainer(TrainConfig(), tmp_path / "lidar", device="cpu", progress=False)
    assert lidar.loss_config == LossConfig.for_lidar(0.3)


def test_the_detector_schedule_reads_the_loss_section_only() -> None:
    """One warm-up default: the schedule has no parameters of its own (it used to default to 20 epochs while
    the schema said 2)."""
    assert not hasattr(losses, "DetectorSchedule")
    assert list(inspect.signature(detector_weight).parameters) == ["loss", "epoch", "last_val_inlier_ratio"]
    default = LossSection()
    switch = next(e for e in range(100) if detector_weight(default, e) == 1.0)
    assert switch == default.warmup_epochs == TrainConfig().loss.warmup_epochs
    assert [detector_weight(LossSection(warmup_epochs=20), e) for e in (0, 19, 20, 35)] == [0.0, 0.0, 1.0, 1.0]


def test_the_inlier_ratio_policy() -> None:
    policy = LossSection(detector_policy="inlier_ratio", inlier_ratio_threshold=0.3)
    assert detector_weight(policy, 0, None) == 0.0  # before the first validation
    assert detector_weight(policy, 3, 0.31) == 1.0
    assert detector_weight(policy, 4, 0.3) == 0.0  # strictly greater, and it can switch back off
    for stale in ({"detector_policy": "recall"}, {"recall_threshold": 0.3}, {"detector_policy": "always"}):
        with pytest.raises(ValidationError):
            LossSection.model_validate(stale)  # the old names are refused, not silently ignored
