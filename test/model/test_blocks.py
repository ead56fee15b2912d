"""KPConv blocks: stacked instance norm, bottleneck wiring, pooling/upsampling, parameter counts (table A.4)."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hd2reg_ros.model.blocks import (LastUnaryBlock, PassThrough, ResnetBottleneckBlock, SimpleBlock,
                                     StackedInstanceNorm, UnaryBlock, max_pool, nearest_upsample, norm)
from hd2reg_ros.model.kernel_points import scaled_kernel_points
from hd2reg_ros.model.pyramid import build_pyramid

KP = scaled_kernel_points(0.125)


@pytest.fixture(scope="module")
def pyramid():
    rng = np.random.default_rng(7)
    return build_pyramid(rng.uniform(0, 1, (400, 3)), rng.uniform(0, 1, (300, 3)), 3, 0.05, 2.5, [20, 20, 20])


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def test_instance_norm_over_stacked_points(rng):
    x = torch.from_numpy(rng.normal(3.0, 2.0, (50, 6)))
    layer = norm(6, "instance")
    got = layer(x).numpy()
    xn = x.numpy()
    manual = (xn - xn.mean(axis=0)) / np.sqrt(xn.var(axis=0) + 1e-5)  # biased variance over all N points
    np.testing.assert_allclose(got, manual, rtol=1e-10, atol=1e-10)
    reference = F.instance_norm(x.T.unsqueeze(0), eps=1e-5).squeeze(0).T  # the reference's [1, C, N] view
    np.testing.assert_allclose(got, reference.numpy(), rtol=1e-8, atol=1e-8)
    layer.eval()
    np.testing.assert_allclose(layer(x).numpy(), got)  # no running stats: same in eval
    assert n_params(layer) == 0 and len(layer.state_dict()) == 0


def test_instance_norm_single_point_and_empty():
    layer = StackedInstanceNorm(4)
    one = layer(torch.randn(1, 4))
    assert one.shape == (1, 4) and torch.all(one == 0)
    assert layer(torch.zeros(0, 4)).shape == (0, 4)
    block = UnaryBlock(3, 4)
    assert block(torch.randn(1, 3)).shape == (1, 4)


def test_batch_norm_kind():
    layer = norm(8, "batch")
    assert isinstance(layer, nn.BatchNorm1d) and layer.momentum == 0.02
    with pytest.raises(ValueError):
        norm(8, "group")


def test_unary_blocks():
    u = UnaryBlock(5, 7, activation=False)
    assert u.mlp.bias is None and isinstance(u.leaky_relu, nn.Identity)
    assert UnaryBlock(5, 7).leaky_relu.negative_slope == 0.1
    last = LastUnaryBlock(64, 34)
    x = torch.randn(9, 64)
    torch.testing.assert_close(last(x), x @ last.mlp.weight.T)
    assert n_params(last) == 64 * 34


def test_simple_and_resnet_shapes(pyramid):
    n0, n1, n2 = (pyramid.num_points(l) for l in range(3))
    x = torch.ones(n0, 1)
    x = SimpleBlock(1, 128, KP, 0.1)(x, pyramid, 0)
    assert x.shape == (n0, 64)
    x = ResnetBottleneckBlock(64, 128, KP, 0.1)(x, pyramid, 0)
    assert x.shape == (n0, 128)
    x = ResnetBottleneckBlock(128, 128, KP, 0.1, strided=True)(x, pyramid, 0)
    assert x.shape == (n1, 128)
    x = ResnetBottleneckBlock(128, 256, KP, 0.2, strided=True)(x, pyramid, 1)
    assert x.shape == (n2, 256)
    x.sum().backward()


def test_identity_vs_unary_shortcut_and_unary1():
    a = ResnetBottleneckBlock(128, 128, KP, 0.1)
    assert isinstance(a.unary_shortcut, PassThrough) and isinstance(a.unary1, UnaryBlock)
    b = ResnetBottleneckBlock(64, 128, KP, 0.1)
    assert isinstance(b.unary_shortcut, UnaryBlock) and isinstance(b.unary_shortcut.leaky_relu, nn.Identity)
    c = ResnetBottleneckBlock(32, 128, KP, 0.1)  # in == out / 4: no first unary
    assert isinstance(c.unary1, PassThrough)
    assert isinstance(b.unary2.leaky_relu, nn.Identity)


def test_strided_shortcut_is_max_pool(pyramid, rng):
    block = ResnetBottleneckBlock(16, 16, KP, 0.1, strided=True)
    with torch.no_grad():
        block.KPConv.weights.zero_()  # main path -> unary2(0) -> instance norm of a constant = 0
    x = torch.from_numpy(rng.normal(0, 1, (pyramid.num_points(0), 16))).float()
    out = block(x, pyramid, 0)
    torch.testing.assert_close(out, F.leaky_relu(max_pool(x, pyramid.pools[0]), 0.1))
    plain = ResnetBottleneckBlock(16, 16, KP, 0.1)
    with torch.no_grad():
        plain.KPConv.weights.zero_()
    torch.testing.assert_close(plain(x, pyramid, 0), F.leaky_relu(x, 0.1))


def test_max_pool_and_nearest_upsample():
    x = torch.tensor([[1.0, -2.0], [3.0, -1.0], [-5.0, -4.0]])
    inds = torch.tensor([[0, 1], [2, 3], [3, 3]])  # 3 = shadow
    torch.testing.assert_close(max_pool(x, inds), torch.tensor([[3.0, -1.0], [0.0, 0.0], [0.0, 0.0]]))
    up = nearest_upsample(x, torch.tensor([[2, 0], [1, 2], [3, 3], [0, 3]]))
    torch.testing.assert_close(up, torch.tensor([[-5.0, -4.0], [3.0, -1.0], [0.0, 0.0], [1.0, -2.0]]))


def test_encoder_parameter_counts_match_table_a4():
    blocks = [
        (SimpleBlock(1, 128, KP, 0.05), 960),
        (ResnetBottleneckBlock(64, 128, KP, 0.05), 29_696),
        (ResnetBottleneckBlock(128, 128, KP, 0.05, strided=True), 23_552),
        (ResnetBottleneckBlock(128, 256, KP, 0.1), 118_784),
        (ResnetBottleneckBlock(256, 256, KP, 0.1), 94_208),
        (ResnetBottleneckBlock(256, 256, KP, 0.1, strided=True), 94_208),
        (ResnetBottleneckBlock(256, 512, KP, 0.2), 475_136),
        (ResnetBottleneckBlock(512, 512, KP, 0.2), 376_832),
        (ResnetBottleneckBlock(512, 512, KP, 0.2, strided=True), 376_832),
        (ResnetBottleneckBlock(512, 1024, KP, 0.4), 1_900_544),
        (ResnetBottleneckBlock(1024, 1024, KP, 0.4), 1_507_328),
    ]
    for block, expected in blocks:
        assert n_params(block) == expected, block
    assert sum(n_params(b) for b, _ in blocks) == 4_998_080
    # the reference's logged count adds the frozen kernel points: 11 KPConvs x 15 x 3 = 495
    assert sum(buf.numel() for b, _ in blocks for buf in b.buffers()) == 495


def test_state_dict_keys_follow_reference_names():
    keys = set(ResnetBottleneckBlock(64, 128, KP, 0.1).state_dict())
    assert keys == {"unary1.mlp.weight", "KPConv.weights", "KPConv.kernel_points", "unary2.mlp.weight",
                    "unary_shortcut.mlp.weight"}
    assert set(SimpleBlock(1, 128, KP, 0.1).state_dict()) == {"KPConv.weights", "KPConv.kernel_points"}


@pytest.mark.cuda
def test_blocks_follow_the_device(pyramid):
    block = ResnetBottleneckBlock(64, 128, KP, 0.1, strided=True)
    x = torch.rand(pyramid.num_points(0), 64)
    expected = block(x, pyramid, 0)
    got = block.to("cuda")(x.cuda(), pyramid.to("cuda"), 0)
    assert got.device.type == "cuda"
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-4, atol=1e-4)


def test_max_pool_paths_agree(rng):
    """The column-by-column maximum (inference) and the gathered amax (autograd) give the reference's max."""
    x = torch.from_numpy(rng.normal(size=(40, 6)).astype(np.float32))
    inds = torch.from_numpy(rng.integers(0, 41, size=(15, 7)))  # 40 = shadow (a zero row)
    reference = torch.cat([x, torch.zeros(1, 6)])[inds].max(dim=1).values
    with torch.no_grad():
        torch.testing.assert_close(max_pool(x, inds), reference)
    leaf = x.clone().requires_grad_(True)
    out = max_pool(leaf, inds)
    torch.testing.assert_close(out.detach(), reference)
    out.sum().backward()
    assert leaf.grad is not None and leaf.grad.abs().sum() > 0
