"""Predator's overlap-attention module on the coarsest points: [self, cross, self] and the cross overlap score.

- self: a DGCNN-style EdgeConv on the k-nearest-neighbour graph of the coarse coordinates (no residual).
- cross: SuperGlue-style multi-head attention with shared weights for both directions, applied sequentially
  (desc_src is updated first, then desc_tgt attends to the updated desc_src), residual.
- cross overlap score: softmax-weighted (temperature exp(eps) + 0.03, eps learnable, init -5) overlap logits of the
  other cloud.

Tensors are (1, C, N) inside the module, as in the reference, so Conv1d/Conv2d weights have the same shapes.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .blocks import normalise_columns


def knn_indices(coords: torch.Tensor, k: int) -> torch.Tensor:
    """(N, 3) -> (N, k) indices of the k nearest other points (self excluded); fewer points than k+1 wraps with
    repeats so the graph stays rectangular."""
    n = coords.shape[0]
    d = torch.cdist(coords, coords)
    kk = min(k + 1, n)
    idx = d.topk(kk, dim=1, largest=False).indices[:, 1:] if n > 1 else torch.zeros(n, 0, dtype=torch.long,
                                                                                      device=coords.device)
    if idx.shape[1] == 0:  # a single point: its own neighbour
        idx = torch.zeros(n, 1, dtype=torch.long, device=coords.device)
    if idx.shape[1] < k:
        reps = math.ceil(k / idx.shape[1])
        idx = idx.repeat(1, reps)[:, :k]
    return idx


def edge_conv(block: nn.Sequential, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """One EdgeConv step of ``block`` (1x1 conv without bias, InstanceNorm2d, LeakyReLU), max over the k edges:
    x (1, C, N), idx (N, k) -> (1, Cout, N).

    The conv of the edge features [x_i, x_j - x_i] is W [x_i; x_j - x_i] = (W_c - W_e) x_i + W_e x_j, so the
    matrix products run on the N points instead of the N k edges (k times fewer multiply-adds), and the norm and
    the max work on the (N, k, Cout) edges in place of a permuted (1, Cout, N, k) copy. Same result as the
    reference's modules up to float round-off (test/model/test_attention.py)."""
    conv, norm, act = block
    c = x.shape[1]
    w = conv.weight[:, :, 0, 0]  # (Cout, 2C)
    w_c, w_e = w[:, :c], w[:, c:]
    feats = x[0].t()  # (N, C)
    edges = (feats @ (w_c - w_e).t()).unsqueeze(1) + (feats @ w_e.t())[idx]  # (N, k, Cout)
    # InstanceNorm2d over the N x k edges of each channel (no affine, no running stats in these blocks).
    edges = normalise_columns(edges.view(-1, edges.shape[2]), norm.eps).view(edges.shape)
    return act(edges).amax(dim=1).t().unsqueeze(0)  # amax: max(dim) would also compute unused arg-max indices


def _in2d(c: int) -> nn.Module:
    return nn.InstanceNorm2d(c)


class SelfEdgeConv(nn.Module):
    """EdgeConv x0 -> x1 -> x2, then conv3 over cat[x0, x1, x2]; (1, C, N) -> (1, C, N)."""

    def __init__(self, dim: int, k: int = 10):
        super().__init__()
        self.k = k
        self.conv1 = nn.Sequential(nn.Conv2d(2 * dim, dim, 1, bias=False), _in2d(dim), nn.LeakyReLU(0.2))
        self.conv2 = nn.Sequential(nn.Conv2d(2 * dim, 2 * dim, 1, bias=False), _in2d(2 * dim), nn.LeakyReLU(0.2))
        self.conv3 = nn.Sequential(nn.Conv2d(4 * dim, dim, 1, bias=False), _in2d(dim), nn.LeakyReLU(0.2))

    def forward(self, coords: torch.Tensor, x0: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """idx: the (N, k) graph of ``coords`` when the caller has it (every self layer of a cloud shares it)."""
        idx = knn_indices(coords, self.k) if idx is None else idx
        x1 = edge_conv(self.conv1, x0, idx)
        x2 = edge_conv(self.conv2, x1, idx)
        x3 = torch.cat([x0, x1, x2], dim=1).unsqueeze(-1)
        return self.conv3(x3).squeeze(-1)


class MultiHeadAttention(nn.Module):
    """Dim-major heads (channel = d * heads + h) as in SuperGlue, so weights map one to one."""

    def __init__(self, heads: int, dim: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention dim {dim} not divisible by {heads} heads")
        self.heads, self.head_dim = heads, dim // heads
        self.merge = nn.Conv1d(dim, dim, 1)
        self.proj = nn.ModuleList([nn.Conv1d(dim, dim, 1) for _ in range(3)])

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        b = query.shape[0]
        q, k, v = [p(x).view(b, self.head_dim, self.heads, -1) for p, x in zip(self.proj, (query, key, value))]
        scores = torch.einsum("bdhn,bdhm->bhnm", q, k) / math.sqrt(self.head_dim)
        msg = torch.einsum("bhnm,bdhm->bdhn", scores.softmax(dim=-1), v)
        return self.merge(msg.reshape(b, self.head_dim * self.heads, -1))


class CrossAttention(nn.Module):
    """AttentionalPropagation: message from the other cloud, MLP on cat[x, message]; returns the residual."""

    def __init__(self, dim: int, heads: int = 4):
        super().__init__()
        self.attn = MultiHeadAttention(heads, dim)
        self.mlp = nn.Sequential(nn.Conv1d(2 * dim, 2 * dim, 1), nn.InstanceNorm1d(2 * dim), nn.ReLU(),
                                 nn.Conv1d(2 * dim, dim, 1))
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([x, self.attn(x, source, source)], dim=1))


class OverlapAttention(nn.Module):
    """The GNN [self, cross, self] + projection heads + cross overlap score.

    forward(coords_src (Ns, 3), coords_tgt (Nt, 3), feats_src (Ns, C_in), feats_tgt (Nt, C_in))
    -> (Ns + Nt, 2 + dim): per coarse point [o_c logit, cross overlap score, projected features].
    """

    def __init__(self, in_dim: int, dim: int = 256, k: int = 10, heads: int = 4,
                 layers: tuple[str, ...] = ("self", "cross", "self")):
        super().__init__()
        self.bottle = nn.Conv1d(in_dim, dim, 1)
        self.layer_names = layers
        self.layers = nn.ModuleList([SelfEdgeConv(dim, k) if n == "self" else CrossAttention(dim, heads)
                                     for n in layers])
        self.proj_gnn = nn.Conv1d(dim, dim, 1)
        self.proj_score = nn.Conv1d(dim, 1, 1)
        self.epsilon = nn.Parameter(torch.tensor(-5.0))

    def forward(self, coords_src: torch.Tensor, coords_tgt: torch.Tensor, feats_src: torch.Tensor,
                feats_tgt: torch.Tensor) -> torch.Tensor:
        d0 = self.bottle(feats_src.t().unsqueeze(0))
        d1 = self.bottle(feats_tgt.t().unsqueeze(0))
        graphs = {}  # the kNN graph of each cloud's coordinates, shared by the self layers (same k)
        for name, layer in zip(self.layer_names, self.layers):
            if name == "cross":
                d0 = d0 + layer(d0, d1)
                d1 = d1 + layer(d1, d0)  # sequential, as in the reference: attends to the updated d0
            else:
                if layer.k not in graphs:
                    graphs[layer.k] = (knn_indices(coords_src, layer.k), knn_indices(coords_tgt, layer.k))
                g0, g1 = graphs[layer.k]
                d0, d1 = layer(coords_src, d0, g0), layer(coords_tgt, d1, g1)
        feats = self.proj_gnn(torch.cat([d0, d1], dim=2))  # (1, dim, Ns+Nt)
        logits = self.proj_score(feats)[0].t()  # (Ns+Nt, 1)
        feats = feats[0].t()  # (Ns+Nt, dim)
        ns = coords_src.shape[0]
        unit = nn.functional.normalize(feats, p=2, dim=1)
        inner = unit[:ns] @ unit[ns:].t()
        temperature = torch.exp(self.epsilon) + 0.03
        o_src = torch.softmax(inner / temperature, dim=1) @ logits[ns:]
        o_tgt = torch.softmax(inner.t() / temperature, dim=1) @ logits[:ns]
        return torch.cat([logits, torch.cat([o_src, o_tgt], dim=0), feats], dim=1)
