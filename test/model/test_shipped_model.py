"""The model shipped in the package: loads with weights_only=True, matches its card, registers a synthetic pair."""

import json

import numpy as np
import pytest
import torch

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.geometry.se3 import invert, rre_deg, rte_m
from hd2reg_ros.model.checkpoint import load_checkpoint, sha256
from hd2reg_ros.model.packaged import PACKAGED_MODELS, packaged_model_path, resolve_checkpoint
from hd2reg_ros.registration.factory import registrar_config_problem
from hd2reg_ros.registration.hd2reg_registrar import SHIPPED_CHECKPOINT, HD2RegRegistrar
from hd2reg_ros.train.synthetic_pairs import SyntheticPairDataset


@pytest.mark.parametrize("name", sorted(PACKAGED_MODELS))
def test_packaged_checkpoint_loads_and_matches_its_card(name):
    path = packaged_model_path(name)
    assert path.is_file(), f"the package must ship {path.name}"
    raw = torch.load(path, weights_only=True)
    data = load_checkpoint(path)
    assert raw["format"] == data["format"]
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["sha256"] == sha256(path)
    assert card["model_config"] == data["model_config"]
    assert card["steps"] == data["step"]
    assert card["notes"]  # where, how and how long it was trained, and what was measured
    assert ModelConfig.model_validate(data["model_config"]).neighbor_limits  # calibrated limits travel with it
    assert data["optimizer"] is None  # inference file: no optimiser state
    assert path.stat().st_size < 10_000_000


def test_checkpoint_names_resolve_to_packaged_files_and_anything_else_is_a_path(tmp_path):
    assert resolve_checkpoint("") == SHIPPED_CHECKPOINT == packaged_model_path("lidar")
    assert resolve_checkpoint("lidar_v2") == packaged_model_path("lidar_v2")
    assert resolve_checkpoint("runs/x/best.pt").as_posix() == "runs/x/best.pt"
    with pytest.raises(KeyError, match="lidar_v2"):
        packaged_model_path("lidar_v3")
    assert registrar_config_problem(Config().with_overrides({"hd2reg.checkpoint": "lidar_v2"}),
                                    {"hd2reg.checkpoint"}) == ""
    assert "no file at lidar_v3" in registrar_config_problem(
        Config().with_overrides({"hd2reg.checkpoint": "lidar_v3"}), {"hd2reg.checkpoint"})


@pytest.fixture(scope="module")
def held_out_pair():
    # Seed 990 is held out: training used 100-159, validation 900-903.
    ds = SyntheticPairDataset(seeds=[990], styles=["urban"], sensors=["hdl64"], distance_ranges=[(1.0, 2.0)],
                              voxel=0.3, pairs_per_world=1, min_correspondences=256)
    return ds[0]


@pytest.mark.parametrize("name", ["", *sorted(PACKAGED_MODELS)])
def test_packaged_models_register_a_synthetic_pair(held_out_pair, name):
    registrar = HD2RegRegistrar(Config().with_overrides({"hd2reg.checkpoint": name}))  # '': the default one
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
