"""Checkpoints: bit-identical round trip with weights_only=True, atomic writes, refusal of foreign files."""

import torch
import pytest

from hd2reg_ros.config import ModelConfig
from hd2reg_ros.model.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint, save_checkpoint
from hd2reg_ros.model.hd2reg import HD2RegNet


def small_config() -> ModelConfig:
    return ModelConfig.lidar(first_feats_dim=16, gnn_feats_dim=32, neighbor_limits=[20, 20, 20, 20])


def test_round_trip_is_bit_identical(tmp_path):
    torch.manual_seed(0)
    cfg = small_config()
    model = HD2RegNet(cfg)
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, optimizer=opt, step=7, metrics={"rr": 0.5})
    data = load_checkpoint(path)
    assert data["step"] == 7 and data["metrics"] == {"rr": 0.5}
    loaded, loaded_cfg = model_from_checkpoint(data)
    assert loaded_cfg == cfg and loaded_cfg.neighbor_limits == [20, 20, 20, 20]
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert any(k.endswith("kernel_points") for k in b)
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed away


def test_plain_torch_load_weights_only_accepts_it(tmp_path):
    cfg = small_config()
    path = save_checkpoint(tmp_path / "m.pt", HD2RegNet(cfg), cfg)
    assert torch.load(path, weights_only=True)["format"] == "hd2reg_ros.checkpoint"


def test_refuses_files_that_are_not_checkpoints(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not an hd2reg_ros checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_weights_that_do_not_fit_are_refused(tmp_path):
    cfg = small_config()
    path = save_checkpoint(tmp_path / "m.pt", HD2RegNet(cfg), cfg)
    data = load_checkpoint(path)
    data["model_config"]["first_feats_dim"] = 32
    with pytest.raises(CheckpointError, match="do not fit"):
        model_from_checkpoint(data)
