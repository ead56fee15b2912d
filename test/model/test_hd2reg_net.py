"""The HD2Reg network: reference parameter counts, output shapes, unit norms and value ranges, gradients."""

import numpy as np
import pytest
import torch

from hd2reg_ros.config import ModelConfig
from hd2reg_ros.model.attention import CrossAttention, OverlapAttention, SelfEdgeConv, knn_indices
from hd2reg_ros.model.hd2reg import OUTPUT_KEYS, HD2RegNet, parameter_count
from hd2reg_ros.model.pyramid import build_pyramid

# hd2reg-reference.md G: totals include 495 frozen kernel-point values, which are buffers here.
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
