"""The trainer: checkpoints on schedule, and a resumed run ends exactly where an uninterrupted one does."""

import json

import pytest
import torch

from hd2reg_ros.config import TrainConfig
from hd2reg_ros.model.checkpoint import load_checkpoint
from hd2reg_ros.train.trainer import Trainer


def tiny_config() -> TrainConfig:
    return TrainConfig.model_validate({
        "model": {"first_feats_dim": 8, "gnn_feats_dim": 16, "norm": "instance"},
        "loss": {"max_points": 128, "warmup_epochs": 1},
        "data": {"train_seeds": [1, 2], "val_seeds": [3], "sensors": ["vlp16"], "styles": ["road"],
                 "pairs_per_world": 2, "max_points": 1500, "min_correspondences": 32, "val_pairs": 1,
                 "num_workers": 0},
        # One thread: multi-threaded CPU backward (scatter-add) sums in varying order, and early training
        # amplifies those round-off differences; with one thread a run is bit-reproducible.
        "optim": {"epoch_steps": 3, "max_steps": 6, "checkpoint_every": 2, "lr": 0.01, "threads": 1},
    })


@pytest.fixture
def restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_resume_matches_an_uninterrupted_run(tmp_path, restore_threads):
    straight = Trainer(tiny_config(), tmp_path / "straight", device="cpu", progress=False)
    straight.run()
    Trainer(tiny_config(), tmp_path / "resumed", device="cpu", progress=False).run(max_steps=4)
    first = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert first["step"] == 4 and first["optimizer"] is not None
    Trainer(tiny_config(), tmp_path / "resumed", device="cpu", progress=False).run(resume=True)

    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert a["step"] == b["step"] == 6 and a["epoch"] == b["epoch"] == 2
    assert a["model_config"]["neighbor_limits"] == b["model_config"]["neighbor_limits"]
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    # Validation ran at each epoch end and the log has one line per step (6 + 2 validations).
    assert [h["step"] for h in a["extra"]["history"]] == [3, 6]
    assert [h["step"] for h in b["extra"]["history"]] == [3, 4, 6]  # a stopped run validates where it stops
    lines = (tmp_path / "straight" / "train_log.jsonl").read_text().splitlines()
    assert sum("validation" in json.loads(line) for line in lines) == 2
    assert (tmp_path / "straight" / "best.pt").exists()
    # The inlier-ratio detector policy reads the validation inlier ratio, under that name.
    assert a["extra"]["last_val_inlier_ratio"] == a["extra"]["history"][-1]["inlier_ratio"]


def test_init_from_starts_at_step_zero_from_the_given_weights(tmp_path, restore_threads):
    """Stage-2 fine-tuning: the weights and limits of another run, a fresh optimiser, a different norm."""
    Trainer(tiny_config(), tmp_path / "stage1", device="cpu", progress=False).run(max_steps=2)
    stage1 = load_checkpoint(tmp_path / "stage1" / "last.pt")
    config = tiny_config().model_copy(deep=True)
    config.model = config.model.model_copy(update={"norm": "cloud_instance"})
    config.optim = config.optim.model_copy(update={"init_from": str(tmp_path / "stage1" / "last.pt"),
                                                   "max_steps": 1})
    config.loss = config.loss.model_copy(update={"detach_detectors": True, "warmup_epochs": 0})
    trainer = Trainer(config, tmp_path / "stage2", device="cpu", progress=False)
    trainer._build(resume=False)
    assert trainer.step == 0 and trainer.model_config.norm == "cloud_instance"
    assert trainer.model_config.neighbor_limits == stage1["model_config"]["neighbor_limits"]
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(value, stage1["state_dict"][key]), key
    trainer.run()
    assert load_checkpoint(tmp_path / "stage2" / "last.pt")["step"] == 1

    wider = tiny_config().model_copy(deep=True)
    wider.model = wider.model.model_copy(update={"first_feats_dim": 16})
    wider.optim = config.optim
    with pytest.raises(ValueError, match="does not fit"):
        Trainer(wider, tmp_path / "bad", device="cpu", progress=False)._build(resume=False)


def test_init_from_takes_a_packaged_model_name(tmp_path, restore_threads):
    """'lidar_v2' resolves to the packaged file: it loads (and then does not fit the tiny recipe's widths)."""
    config = tiny_config().model_copy(deep=True)
    config.optim = config.optim.model_copy(update={"init_from": "lidar_v2"})
    with pytest.raises(ValueError, match="optim.init_from lidar_v2 does not fit"):
        Trainer(config, tmp_path / "named", device="cpu", progress=False)._build(resume=False)
