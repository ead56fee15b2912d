"""The factorised EdgeConv equals the reference modules over materialised edge features."""

import torch

from hd2reg_ros.model.attention import SelfEdgeConv, edge_conv, knn_indices


def reference_edges(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(1, 2C, N, k) edge features [x_i, x_j - x_i], as the reference builds them."""
    feats = x[0].t()
    neighbours = feats[idx]
    centre = feats.unsqueeze(1).expand_as(neighbours)
    return torch.cat([centre, neighbours - centre], dim=2).permute(2, 0, 1).unsqueeze(0)


def test_edge_conv_matches_the_block_over_edge_features():
    torch.manual_seed(0)
    x = torch.randn(1, 16, 50)
    idx = knn_indices(torch.randn(50, 3), 10)
    block = SelfEdgeConv(16).conv2  # conv 2C -> 2C, InstanceNorm2d, LeakyReLU
    with torch.no_grad():
        expected = block(reference_edges(x, idx)).max(dim=-1).values
        torch.testing.assert_close(edge_conv(block, x, idx), expected, atol=1e-5, rtol=1e-5)


def test_self_edge_conv_matches_the_reference_layer():
    torch.manual_seed(1)
    layer = SelfEdgeConv(16, k=5).eval()
    coords, x0 = torch.randn(40, 3), torch.randn(1, 16, 40)
    idx = knn_indices(coords, layer.k)
    x1 = layer.conv1(reference_edges(x0, idx)).max(dim=-1).values
    x2 = layer.conv2(reference_edges(x1, idx)).max(dim=-1).values
    expected = layer.conv3(torch.cat([x0, x1, x2], dim=1).unsqueeze(-1)).squeeze(-1)
    with torch.no_grad():
        torch.testing.assert_close(layer(coords, x0), expected, atol=1e-4, rtol=1e-4)
