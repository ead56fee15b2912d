"""The model shipped in the package: loads with weights_only=True, matches its card, registers a synthetic pair."""

import json

import numpy as np
import pytest
import torch

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.geometry.se3 import invert, rre_deg, rte_m
from hd2reg_ros.model.checkpoint import load_checkpoint, sha256
from hd2reg_ros.registration.hd2reg_registrar import SHIPPED_CHECKPOINT, HD2RegRegistrar
from hd2reg_ros.train.synthetic_pairs import SyntheticPairDataset

CARD = SHIPPED_CHECKPOINT.with_suffix(".json")


def test_shipped_checkpoint_loads_and_matches_its_card():
    assert SHIPPED_CHECKPOINT.is_file(), "the package must ship hd2reg_ros/weights/hd2reg_lidar.pt"
    raw = torch.load(SHIPPED_CHECKPOINT, weights_only=True)
    data = load_checkpoint(SHIPPED_CHECKPOINT)
    assert raw["format"] == data["format"]
    card = json.loads(CARD.read_text())
    assert card["sha256"] == sha256(SHIPPED_CHECKPOINT)
    assert card["model_config"] == data["model_config"]
    assert card["steps"] == data["step"]
    assert ModelConfig.model_validate(data["model_config"]).neighbor_limits  # calibrated limits travel with it
    assert data["optimizer"] is None  # inference file: no optimiser state
    assert SHIPPED_CHECKPOINT.stat().st_size < 10_000_000


@pytest.fixture(scope="module")
def held_out_pair():
    # Seed 990 is held out: training used 100-159, validation 900-903.
    ds = SyntheticPairDataset(seeds=[990], styles=["urban"], sensors=["hdl64"], distance_ranges=[(1.0, 2.0)],
                              voxel=0.3, pairs_per_world=1, min_correspondences=256)
    return ds[0]


def test_shipped_model_registers_a_synthetic_pair(held_out_pair):
    registrar = HD2RegRegistrar(Config())  # the default checkpoint is the shipped one
    s = held_out_pair
    result = registrar.register_prepared(registrar.prepare(s.src.astype(np.float64)),
                                         registrar.prepare(s.tgt.astype(np.float64)))
    assert result.success, result.reason
    assert rre_deg(result.T_target_source, s.T_tgt_src) < 1.0
    assert rte_m(result.T_target_source, s.T_tgt_src) < 0.3
    assert np.allclose(invert(invert(result.T_target_source)), result.T_target_source)


def test_features_command_dumps_every_head(tmp_path, held_out_pair):
    from hd2reg_ros.cli import main
    from hd2reg_ros.data.cloud_io import write_points

    write_points(tmp_path / "s.bin", held_out_pair.src.astype(np.float64))
    write_points(tmp_path / "t.bin", held_out_pair.tgt.astype(np.float64))
    out = tmp_path / "f.npz"
    assert main(["features", str(tmp_path / "s.bin"), str(tmp_path / "t.bin"), "--checkpoint",
                 str(SHIPPED_CHECKPOINT), "--out", str(out)]) == 0
    f = np.load(out)
    for side in ("src", "tgt"):
        n = len(f[f"{side}_points"])
        assert f[f"{side}_f_low"].shape == f[f"{side}_f_high"].shape == (n, 32)
        np.testing.assert_allclose(np.linalg.norm(f[f"{side}_f_high"], axis=1), 1.0, atol=1e-5)
        for key in ("s_low", "s_high", "overlap"):
            assert f[f"{side}_{key}"].shape == (n,) and np.all((f[f"{side}_{key}"] >= 0) & (f[f"{side}_{key}"] <= 1))
