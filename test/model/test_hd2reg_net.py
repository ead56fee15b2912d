"""The HD2Reg network: reference parameter counts, output shapes, unit norms and value ranges, gradients."""

import numpy as np
import pytest
import torch

from hd2reg_ros.config import ModelConfig
from hd2reg_ros.model.attention import CrossAttention, OverlapAttention, SelfEdgeConv, knn_indices
from hd2reg_ros.model.hd2reg import OUTPUT_KEYS, HD2RegNet, parameter_count
from hd2reg_ros.model.pyramid import build_pyramid

# The released models' parameter totals include 495 frozen kernel-point values, which are buffers here.
REFERENCE_3DMATCH = 7_433_715 - 495
REFERENCE_KITTI = 22_783_283 - 495


def test_parameter_counts_match_the_reference():
    assert parameter_count(HD2RegNet(ModelConfig.indoor())) == REFERENCE_3DMATCH
    assert parameter_count(HD2RegNet(ModelConfig.lidar(first_feats_dim=256, gnn_feats_dim=256))) == \
        REFERENCE_KITTI


def test_attention_module_counts():
    assert parameter_count(SelfEdgeConv(256)) == 655_360
    assert parameter_count(CrossAttention(256)) == 657_152
    gnn = OverlapAttention(1024, 256)
    # bottleneck 262,400 + 2 self + cross + proj 66,049 + epsilon
    assert parameter_count(gnn) == 262_400 + 2 * 655_360 + 657_152 + 66_049 + 1


def test_knn_excludes_self_and_handles_tiny_clouds():
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [7, 0, 0]])
    idx = knn_indices(pts, 2)
    assert idx.tolist() == [[1, 2], [0, 2], [1, 0], [2, 1]]
    assert knn_indices(pts[:1], 10).shape == (1, 10)


@pytest.fixture(scope="module")
def small_pair():
    rng = np.random.default_rng(0)
    src = rng.uniform(-3, 3, size=(1500, 3))
    tgt = src[:1200] + rng.normal(scale=0.02, size=(1200, 3))
    cfg = ModelConfig.lidar(first_voxel=0.15, first_feats_dim=16, gnn_feats_dim=32)
    pyramid = build_pyramid(src, tgt, 4, cfg.first_voxel, cfg.conv_radius, [20, 20, 20, 20])
    return cfg, pyramid


def test_outputs_shapes_norms_ranges_and_gradients(small_pair):
    cfg, pyramid = small_pair
    torch.manual_seed(0)
    net = HD2RegNet(cfg)
    out = net(pyramid)
    n0 = pyramid.num_points(0)
    assert set(out) == set(OUTPUT_KEYS)
    for key in ("f_low", "f_high"):
        assert out[key].shape == (n0, cfg.final_feats_dim)
        torch.testing.assert_close(out[key].norm(dim=1), torch.ones(n0))
    for key in ("s_low", "s_high", "overlap"):
        assert out[key].shape == (n0,)
        assert torch.all((out[key] >= 0) & (out[key] <= 1))
    loss = sum(v.sum() for v in out.values())
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_kernel_points_are_buffers_and_deterministic(small_pair):
    cfg, _ = small_pair
    a, b = HD2RegNet(cfg).state_dict(), HD2RegNet(cfg).state_dict()
    kp_keys = [k for k in a if k.endswith("kernel_points")]
    assert len(kp_keys) == 11
    for k in kp_keys:
        torch.testing.assert_close(a[k], b[k])


def _clouds():
    rng = np.random.default_rng(3)
    src = rng.uniform(-3, 3, size=(1500, 3))
    tgt = src[:1200] * 1.3 + rng.normal(scale=0.02, size=(1200, 3))  # different statistics from src
    return src, tgt


def test_per_cloud_encoding_reused_equals_the_pair_forward():
    """With 'cloud_instance' a frame encoded alone and stacked later gives the pair forward's outputs."""
    from hd2reg_ros.model.hd2reg import stack_encodings
    from hd2reg_ros.model.pyramid import build_cloud_pyramid, stack_pyramids

    src, tgt = _clouds()
    limits = [20, 20, 20, 20]
    cfg = ModelConfig.lidar(first_voxel=0.15, first_feats_dim=16, gnn_feats_dim=32)
    assert cfg.norm == "cloud_instance"
    torch.manual_seed(0)
    net = HD2RegNet(cfg).eval()
    assert net.encoder_is_per_cloud
    pa, pb = (build_cloud_pyramid(c, 4, cfg.first_voxel, cfg.conv_radius, limits) for c in (src, tgt))
    pair = build_pyramid(src, tgt, 4, cfg.first_voxel, cfg.conv_radius, limits)
    with torch.no_grad():
        reference = net(pair)
        reused = net.decode(stack_pyramids(pa, pb), stack_encodings(net.encode(pa), net.encode(pb)))
    for key in OUTPUT_KEYS:
        torch.testing.assert_close(reused[key], reference[key], atol=1e-5, rtol=1e-4)

    # The stacked (reference) norm couples the clouds: the same src encoder features change with the partner.
    stacked = HD2RegNet(cfg.model_copy(update={"norm": "instance"})).eval()
    assert not stacked.encoder_is_per_cloud
    with torch.no_grad():
        alone = stacked.encode(pa).skip0
        in_pair = stacked.encode(pair).skip0[: pa.num_points(0)]
    assert (alone - in_pair).abs().max() > 1e-3


def test_detached_detectors_same_values_no_descriptor_gradient():
    src, tgt = _clouds()
    cfg = ModelConfig.lidar(first_voxel=0.15, first_feats_dim=16, gnn_feats_dim=32)
    pyramid = build_pyramid(src, tgt, 4, cfg.first_voxel, cfg.conv_radius, [20, 20, 20, 20])
    torch.manual_seed(0)
    net = HD2RegNet(cfg)
    shared = net.decoder1.mlp.weight  # feeds F^H, O and S^H
    for detach in (False, True):
        net.zero_grad()
        out = net(pyramid, detach_detectors=detach)
        (out["s_high"].sum() + out["s_low"].sum()).backward()
        grad = shared.grad.abs().sum() if shared.grad is not None else torch.tensor(0.0)
        assert (grad == 0) == detach
        if detach:  # the saliency rows of the output heads still learn
            assert net.decoder0.mlp.weight.grad[cfg.final_feats_dim + 1].abs().sum() > 0
            assert net.low_branch.mlp.weight.grad[cfg.final_feats_dim].abs().sum() > 0
        values = {k: v.detach() for k, v in out.items()}
        if not detach:
            reference = values
    for key in OUTPUT_KEYS:
        torch.testing.assert_close(values[key], reference[key])
