"""KPConv network blocks of Predator/HD2Reg (``models/blocks.py``) on a stacked :class:`Pyramid`.

Every block has ``forward(x, pyramid, layer)`` with x the (N_layer, C) features of the stacked points of
``layer``; strided blocks return features on ``layer + 1``. Unary blocks ignore the pyramid.

Submodule names (``mlp``, ``batch_norm``, ``KPConv``, ``batch_norm_conv``, ``unary1``, ``unary2``,
``unary_shortcut``, ``leaky_relu``) are the reference's, so a Predator/HD2Reg state dict maps onto these blocks
key for key (instance norm holds no state).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from hd2reg_ros.model.kpconv import KPConv
from hd2reg_ros.model.pyramid import Pyramid

LEAKY_SLOPE = 0.1
BATCH_NORM_MOMENTUM = 0.02


def _pad_zero_row(x: Tensor) -> Tensor:
    """(N, C) -> (N + 1, C) with a zero shadow row appended."""
    return torch.cat([x, x.new_zeros((1, x.shape[1]))], dim=0)


def max_pool(x: Tensor, inds: Tensor) -> Tensor:
    """Max over each row's neighbours; shadow indices (== N) read a zero row.

    Args:
        x: (N, C) features.
        inds: (Nq, H) int64 indices into x, N = shadow.

    Returns:
        (Nq, C). Since the shadow row is 0, a query with any shadow neighbour gets max(real..., 0).

    Without autograd the maximum is taken column by column of ``inds`` into one (Nq, C) buffer, never
    materialising the (Nq, H, C) gather (memory-bound on CPU); with it, ``amax`` of the gather
    (``max(dim).values`` also computes the arg-max indices, which the forward pass does not need).
    """
    padded = _pad_zero_row(x)
    if torch.is_grad_enabled() and x.requires_grad:
        return padded.index_select(0, inds.reshape(-1)).view(*inds.shape, x.shape[1]).amax(dim=1)
    columns = inds.t().contiguous()
    out = padded.index_select(0, columns[0])
    for column in columns[1:]:
        torch.maximum(out, padded.index_select(0, column), out=out)
    return out


def nearest_upsample(x: Tensor, upsample_inds: Tensor) -> Tensor:
    """Each fine point takes the feature of its first (closest) coarse neighbour; shadow -> zero row.

    Args:
        x: (N_coarse, C) features of layer l+1.
        upsample_inds: (N_fine, H) int64 indices into layer l+1 sorted by distance, shadow = N_coarse.

    Returns:
        (N_fine, C).
    """
    return _pad_zero_row(x).index_select(0, upsample_inds[:, 0])


def normalise_columns(x: Tensor, eps: float) -> Tensor:
    """(x - mean) / sqrt(var + eps) per column of (M, C) x, biased variance, in two passes: mean, then the
    centred squares. ``torch.var_mean`` over the outer dimension of an (M, C) tensor is several times slower on
    CPU (it reduces across rows with strided reads); this is the same arithmetic (the encoder stage of
    ``scripts/bench_registration.py --stages``)."""
    centred = x - x.mean(dim=0, keepdim=True)
    return centred * torch.rsqrt(centred.square().mean(dim=0, keepdim=True) + eps)


class StackedInstanceNorm(nn.Module):
    """Predator's "BatchNormBlock": per-channel normalisation over all stacked points of a layer.

    Same as ``InstanceNorm1d(C, affine=False, track_running_stats=False, eps)`` on the [1, C, N] view (biased
    variance, identical in train and eval), computed directly so that N = 1 yields zeros instead of the
    reference's error / squeeze bug. No parameters or buffers. The statistics mix the two clouds of a pair, so a
    cloud's features depend on its partner.
    """

    def __init__(self, num_channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_channels = int(num_channels)
        self.eps = float(eps)

    def extra_repr(self) -> str:
        return f"{self.num_channels}, eps={self.eps:g}"

    def _normalise(self, x: Tensor) -> Tensor:
        if x.shape[0] == 0:
            return x
        return normalise_columns(x, self.eps)

    def forward(self, x: Tensor, lengths: Sequence[int] | None = None) -> Tensor:
        """x: (N, C) -> (N, C); ``lengths`` (the clouds' point counts) is ignored."""
        return self._normalise(x)


class CloudInstanceNorm(StackedInstanceNorm):
    """Instance normalisation per cloud: each cloud of the stack is normalised with its own statistics.

    A cloud's encoder features then depend on that cloud alone, so odometry can encode each frame once and reuse
    it for both pairs it belongs to (the pair-dependent part starts at the overlap attention).
    """

    def forward(self, x: Tensor, lengths: Sequence[int] | None = None) -> Tensor:
        """x: (N, C) stacked clouds of ``lengths`` points (None: one cloud) -> (N, C)."""
        if lengths is None or len(lengths) == 1:
            return self._normalise(x)
        return torch.cat([self._normalise(part) for part in torch.split(x, [int(n) for n in lengths])], dim=0)


class BatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d(C, momentum=0.02)`` (running statistics in eval) with the norms' ``(x, lengths)`` call."""

    def __init__(self, num_channels: int) -> None:
        super().__init__(num_channels, momentum=BATCH_NORM_MOMENTUM)

    def forward(self, x: Tensor, lengths: Sequence[int] | None = None) -> Tensor:
        return super().forward(x)


NORM_KINDS = ("instance", "cloud_instance", "batch")


def norm(num_channels: int, kind: str = "instance") -> nn.Module:
    """Normalisation of (N, C) stacked features, called as ``norm(x, lengths)``.

    ``'instance'``: :class:`StackedInstanceNorm` (the reference's actual behaviour); ``'cloud_instance'``:
    :class:`CloudInstanceNorm` (per cloud, lets odometry reuse a frame's encoder features); ``'batch'``: true
    batch norm (running statistics in eval; per point in eval, so also reusable).
    """
    if kind == "instance":
        return StackedInstanceNorm(num_channels)
    if kind == "cloud_instance":
        return CloudInstanceNorm(num_channels)
    if kind == "batch":
        return BatchNorm(num_channels)
    raise ValueError(f"norm kind must be one of {NORM_KINDS}, got {kind!r}")


def _lengths(pyramid: Pyramid | None, layer: int) -> tuple[int, ...] | None:
    return None if pyramid is None else tuple(pyramid.lengths[layer])


class PassThrough(nn.Module):
    """Identity with the blocks' ``(x, pyramid, layer)`` call (no parameters, so state-dict keys are unchanged)."""

    def forward(self, x: Tensor, pyramid: Pyramid | None = None, layer: int = 0) -> Tensor:
        return x


class UnaryBlock(nn.Module):
    """Linear(in, out, no bias) -> norm -> LeakyReLU(0.1) (activation optional)."""

    def __init__(self, in_dim: int, out_dim: int, norm_kind: str = "instance", activation: bool = True) -> None:
        super().__init__()
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.mlp = nn.Linear(self.in_dim, self.out_dim, bias=False)
        self.batch_norm = norm(self.out_dim, norm_kind)
        self.leaky_relu = nn.LeakyReLU(LEAKY_SLOPE) if activation else nn.Identity()

    def forward(self, x: Tensor, pyramid: Pyramid | None = None, layer: int = 0) -> Tensor:
        """x: (N, in) features of ``layer`` -> (N, out); the pyramid gives the per-cloud split to the norm."""
        return self.leaky_relu(self.batch_norm(self.mlp(x), _lengths(pyramid, layer)))


class LastUnaryBlock(nn.Module):
    """Linear(in, out, no bias); no norm, no activation (the output head)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.mlp = nn.Linear(self.in_dim, self.out_dim, bias=False)

    def forward(self, x: Tensor, pyramid: Pyramid | None = None, layer: int = 0) -> Tensor:
        """x: (N, in) -> (N, out)."""
        return self.mlp(x)


class SimpleBlock(nn.Module):
    """KPConv(in -> out/2) on the layer's conv neighbours -> norm -> LeakyReLU(0.1).

    The output dimension is ``out_dim // 2`` as in the reference (block 0 of the encoder: 1 -> 128 gives 64).
    """

    def __init__(self, in_dim: int, out_dim: int, kernel_points: Tensor | np.ndarray, sigma: float,
                 norm_kind: str = "instance") -> None:
        super().__init__()
        self.in_dim, self.out_dim = int(in_dim), int(out_dim) // 2
        self.KPConv = KPConv(self.in_dim, self.out_dim, kernel_points, sigma)
        self.batch_norm = norm(self.out_dim, norm_kind)
        self.leaky_relu = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(self, x: Tensor, pyramid: Pyramid, layer: int) -> Tensor:
        """x: (N_layer, in) -> (N_layer, out/2)."""
        pts = pyramid.points[layer]
        return self.leaky_relu(self.batch_norm(self.KPConv(pts, pts, pyramid.neighbors[layer], x, pyramid.cache),
                                               _lengths(pyramid, layer)))


class ResnetBottleneckBlock(nn.Module):
    """Bottleneck residual KPConv block (``resnetb`` / ``resnetb_strided``).

    Main path: unary in -> out/4 (Identity when in == out/4) -> KPConv(out/4 -> out/4) -> norm -> LReLU ->
    unary out/4 -> out with norm and no activation. Shortcut: Identity when in == out, else a unary with norm and
    no activation; when strided, a max-pool over the pool neighbours comes first. Output = LReLU(main + shortcut).
    Strided: queries are ``points[layer + 1]``, supports ``points[layer]``, neighbours ``pools[layer]``.
    """

    def __init__(self, in_dim: int, out_dim: int, kernel_points: Tensor | np.ndarray, sigma: float,
                 norm_kind: str = "instance", strided: bool = False) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.strided = int(in_dim), int(out_dim), bool(strided)
        mid = self.out_dim // 4
        self.unary1 = PassThrough() if self.in_dim == mid else UnaryBlock(self.in_dim, mid, norm_kind)
        self.KPConv = KPConv(mid, mid, kernel_points, sigma)
        self.batch_norm_conv = norm(mid, norm_kind)
        self.unary2 = UnaryBlock(mid, self.out_dim, norm_kind, activation=False)
        self.unary_shortcut = (PassThrough() if self.in_dim == self.out_dim
                               else UnaryBlock(self.in_dim, self.out_dim, norm_kind, activation=False))
        self.leaky_relu = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(self, x: Tensor, pyramid: Pyramid, layer: int) -> Tensor:
        """x: (N_layer, in) -> (N_layer, out), or (N_{layer+1}, out) when strided."""
        out_layer = layer + 1 if self.strided else layer
        if self.strided:
            q_pts, s_pts, inds = pyramid.points[layer + 1], pyramid.points[layer], pyramid.pools[layer]
        else:
            q_pts = s_pts = pyramid.points[layer]
            inds = pyramid.neighbors[layer]
        main = self.unary1(x, pyramid, layer)
        main = self.leaky_relu(self.batch_norm_conv(self.KPConv(q_pts, s_pts, inds, main, pyramid.cache),
                                                    _lengths(pyramid, out_layer)))
        main = self.unary2(main, pyramid, out_layer)
        shortcut = max_pool(x, inds) if self.strided else x
        return self.leaky_relu(main + self.unary_shortcut(shortcut, pyramid, out_layer))
