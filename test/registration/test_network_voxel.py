"""The network's voxel under ``hd2reg.network_points``: a dense cloud goes through the network at a coarser voxel,
the geometry after the match stays at the model's voxel."""

import numpy as np
import pytest
import torch

from hd2reg_ros.config import Config, ModelConfig
from hd2reg_ros.geometry.se3 import random_transform, rre_deg, rte_m, transform_points
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.model.hd2reg import HD2RegNet
from hd2reg_ros.model.pyramid import build_pyramid
from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
from scene_helpers import structured_scene
from test_hd2reg_matching import oracle_outputs

VOXEL = 0.3


def small_model(first_voxel: float = VOXEL) -> HD2RegNet:
    torch.manual_seed(0)
    return HD2RegNet(ModelConfig.lidar(first_voxel=first_voxel, first_feats_dim=16, gnn_feats_dim=32,
                                       neighbor_limits=[30] * 4)).eval()


def registrar(model=None, **hd2reg) -> HD2RegRegistrar:
    config = Config().with_overrides({f"hd2reg.{k}": v for k, v in hd2reg.items()})
    if model is None:
        return HD2RegRegistrar(config, model_config=ModelConfig.lidar())
    return HD2RegRegistrar(config, model=model)


@pytest.fixture(scope="module")
def scene():
    return structured_scene(11)


def test_the_network_on_a_scaled_cloud_is_the_network_with_scaled_radii(scene):
    """The premise: KPConv kernels and extents in metres, the attention's kNN graph scale-free. A frame the
    registrar sends through the network at s times the model's voxel (coordinates divided by s) gets the outputs
    of the same weights with every radius times s on the cloud as it is."""
    base = small_model()
    # The coarsest scale, 2: a power of two, so dividing the coordinates by it moves no point across a voxel.
    reg = registrar(base, network_points=100, max_voxel_scale=2.0)
    a, b = reg.prepare(scene), reg.prepare(scene[::2] + 0.05)
    assert a.voxel_scale == b.voxel_scale == 2.0
    out_a, out_b, _ = reg.features(a, b)
    s = 2.0
    scaled = HD2RegNet(ModelConfig.lidar(first_voxel=s * VOXEL, first_feats_dim=16, gnn_feats_dim=32,
                                         neighbor_limits=[30] * 4)).eval()
    scaled.load_state_dict({k: v * s if k.endswith("kernel_points") else v for k, v in base.state_dict().items()})
    mc = base.config
    with torch.no_grad():
        ref = scaled(build_pyramid(a.points, b.points, 4, s * VOXEL, mc.conv_radius, mc.neighbor_limits))
    for key in out_a:
        np.testing.assert_allclose(out_a[key], ref[key].numpy()[:len(a.points)], atol=2e-5, rtol=1e-4)
        np.testing.assert_allclose(out_b[key], ref[key].numpy()[len(a.points):], atol=2e-5, rtol=1e-4)


def test_a_dense_cloud_goes_through_the_network_coarser_and_keeps_its_geometry(scene):
    geometry = grid_subsample(scene, VOXEL)
    budget = len(geometry) // 2
    frame = registrar(network_points=budget).prepare(scene)
    np.testing.assert_array_equal(frame.geometry, geometry)
    assert frame.voxel_scale > 1.0 and len(frame.points) < len(geometry)
    np.testing.assert_array_equal(frame.points, grid_subsample(geometry, frame.voxel_scale * VOXEL))
    # The finest scale that meets the budget: one step finer is over it.
    scales = registrar().voxel_scales()
    assert scales[:3] == pytest.approx([1.0, 4 / 3, 5 / 3])
    k = scales.index(frame.voxel_scale)
    assert len(frame.points) <= budget or k == len(scales) - 1
    assert len(grid_subsample(geometry, scales[k - 1] * VOXEL)) > budget
    # Under the budget, with it off, or for the paper's pipeline (SVD last, no GICP), the network sees the
    # geometry itself.
    for reg in (registrar(network_points=len(geometry)), registrar(network_points=0),
                registrar(network_points=budget, refine="none")):
        same = reg.prepare(scene)
        assert same.voxel_scale == 1.0 and same.points is same.geometry


def test_the_scale_is_a_function_of_the_cloud_alone(scene):
    """No state between calls: a cloud under the budget goes through at the model's voxel whatever came before,
    so a pair's result does not depend on the history of the registrar."""
    sparse = scene[np.random.default_rng(0).random(len(scene)) < 0.5]
    budget = len(grid_subsample(sparse, VOXEL))
    reg = registrar(network_points=budget)
    assert reg.prepare(scene).voxel_scale > 1.0
    assert reg.prepare(sparse).voxel_scale == 1.0
    assert reg.prepare(scene).voxel_scale == registrar(network_points=budget).prepare(scene).voxel_scale


def test_a_pair_at_two_scales_is_matched_at_the_finer_one(scene):
    model = small_model()
    reg = registrar(model, network_points=len(grid_subsample(scene, VOXEL)) // 2)
    coarse = reg.prepare(scene)
    assert coarse.voxel_scale > 1.0
    fine = registrar(model, network_points=0).prepare(scene[::2])
    assert fine.voxel_scale == 1.0
    out_c, out_f, _ = reg.features(coarse, fine)
    assert coarse.voxel_scale == 1.0 and coarse.points is coarse.geometry
    assert len(out_c["f_low"]) == len(coarse.points) and len(out_f["f_low"]) == len(fine.points)
    # The re-prepared frame's outputs are those of a fresh preparation at that scale.
    again = registrar(model, network_points=0).prepare(scene)
    ref_c, _, _ = registrar(model, network_points=0).features(again, fine)
    np.testing.assert_allclose(out_c["f_low"], ref_c["f_low"], atol=1e-5)


def test_the_geometry_after_the_match_is_judged_on_the_model_voxel(scene):
    """Matching on coarse points (oracle descriptors), GICP and the acceptance on the finer clouds: the result is
    as precise as the fine clouds allow and its overlap counts the fine points."""
    rng = np.random.default_rng(3)
    T_gt = random_transform(rng, max_angle_deg=30.0, max_translation=5.0)
    tgt_geo = grid_subsample(scene, VOXEL)
    src_geo = grid_subsample(transform_points(np.linalg.inv(T_gt), scene[rng.random(len(scene)) < 0.8]), VOXEL)
    src, tgt = grid_subsample(src_geo, 0.5), grid_subsample(tgt_geo, 0.5)
    reg = registrar()
    fs, ft = oracle_outputs(src, tgt, T_gt, rng, outlier_fraction=0.5, radius=0.4)
    result = reg.register_features(src, tgt, fs, ft, source_surface=reg.surface(src_geo),
                                   target_surface=reg.surface(tgt_geo))
    assert result.success, result.reason
    assert rre_deg(result.T_target_source, T_gt) < 0.05 and rte_m(result.T_target_source, T_gt) < 0.02
    assert result.counts["overlap_points"] > len(src)  # counted on the source geometry, not the coarse points


def test_a_failed_coarse_pair_is_matched_again_at_the_model_voxel(scene, monkeypatch):
    """The budget never costs a registration: a refusal at the coarser voxel is retried at the model's; the
    frames keep both encodings, so the next pair is coarse again without encoding anything twice."""
    from hd2reg_ros.registration.result import RegistrationResult

    model = small_model()
    reg = registrar(model, network_points=100)  # over the budget at every scale: the coarsest, 5/3
    a, b, c = reg.prepare(scene), reg.prepare(scene + 0.02), reg.prepare(scene - 0.02)
    assert a.voxel_scale == b.voxel_scale == c.voxel_scale > 1.0
    coarse_scale, n_coarse = a.voxel_scale, len(a.points)
    seen = []

    def only_fine_succeeds(src, tgt, fs, ft, **kwargs):
        seen.append(len(src))
        ok = len(src) > n_coarse
        return RegistrationResult(np.eye(4), success=ok, reason="" if ok else "acceptance: test", counts={},
                                  timings_ms={})

    monkeypatch.setattr(reg, "register_features", only_fine_succeeds)
    encoded = []
    encode = reg._encode
    monkeypatch.setattr(reg, "_encode", lambda frame: encoded.append(frame) or encode(frame))
    result = reg.register_prepared(a, b)
    assert result.success and seen == [n_coarse, len(a.geometry)]
    assert result.counts["voxel_scale"] == 1.0 and result.counts["coarse_voxel_scale"] == coarse_scale
    assert result.timings_ms["coarse_attempt"] > 0.0
    assert encoded == [a, b]  # each encoded once more, at the model's voxel
    # The next pair (b as the target of c, as in odometry) goes back to the coarse voxel: b's coarse encoding
    # is reused, nothing is encoded.
    encoded.clear()
    seen.clear()
    monkeypatch.setattr(reg, "register_features", lambda src, tgt, fs, ft, **kw: seen.append(len(src)) or
                        RegistrationResult(np.eye(4), success=True, counts={}, timings_ms={}))
    nxt = reg.register_prepared(c, b)
    assert nxt.success and nxt.counts["voxel_scale"] == coarse_scale and seen == [len(c.points)]
    assert b.voxel_scale == coarse_scale and encoded == []
