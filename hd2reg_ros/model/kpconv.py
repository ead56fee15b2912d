"""Rigid KPConv (Predator's variant: linear influence, sum aggregation, D3Feat neighbour-count normalisation)."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

# Coordinate of the shadow support appended after the real ones: far from every kernel point, so its influence is 0.
SHADOW_COORD = 1e6
# Up to this many input channels the aggregation runs channels-first, (c, Cin, H) @ (c, H, K), on the influences'
# contiguous layout: for the finest layer's 1- and 8-channel convs the batched (c, K, H) @ (c, H, Cin) product
# leaves most of each tiny GEMM idle and is 2-4x slower; from 16 channels on it is the faster of the two (a
# throwaway timing of both at the pyramid's shapes: the shipped encoder 5-7 % faster, e.g. 142.7 -> 132.3 ms per
# KITTI-size cloud in one process, alternating; the encoder stage of scripts/bench_registration.py --stages).
CHANNELS_FIRST_MAX_CIN = 8


class KPConv(nn.Module):
    """Kernel point convolution on a stacked batch with a fixed-width neighbour matrix.

    ``out[q] = sum_k sum_h max(0, 1 - |s[n_qh] - q - kp_k| / sigma) * x[n_qh] @ W_k``, divided (when
    ``normalize_by_neighbors``) by the number of neighbours h whose input feature row sums to > 0, floored at 1.

    State dict: ``weights`` (K, Cin, Cout) is the only trainable tensor; ``kernel_points`` (K, 3) is a
    persistent *buffer*: saved in checkpoints like the reference's frozen ``nn.Parameter`` but not returned by
    ``parameters()``, so optimisers never see it and parameter counts exclude it (the reference log counts 45
    per KPConv extra). The key names match Predator's, so its state dicts load unchanged.

    Memory: queries are processed in chunks; per chunk the big intermediates are the influence tensor
    (c, K, H) and the gathered features (c, H, Cin). With autograd only the influences and the (Nq, K*Cin)
    aggregated features are kept for backward.
    """

    def __init__(self, in_dim: int, out_dim: int, kernel_points: Tensor | np.ndarray, sigma: float,
                 normalize_by_neighbors: bool = True, chunk_elements: int = 1 << 21) -> None:
        """
        Args:
            in_dim: Cin.
            out_dim: Cout.
            kernel_points: (K, 3) kernel points in metres (already scaled by the conv radius).
            sigma: influence extent in metres (``KP_extent * dl_l``).
            normalize_by_neighbors: apply the D3Feat/Predator neighbour-count normalisation.
            chunk_elements: target size of the per-chunk (c, H, max(K, Cin)) intermediates, in elements.
        """
        super().__init__()
        kp = torch.as_tensor(kernel_points, dtype=torch.float32).detach()
        if kp.ndim != 2 or kp.shape[1] != 3:
            raise ValueError(f"kernel_points must be (K, 3), got {tuple(kp.shape)}")
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be positive, got {sigma}")
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)
        self.num_kernel_points = int(kp.shape[0])
        self.sigma = float(sigma)
        self.normalize_by_neighbors = bool(normalize_by_neighbors)
        self.chunk_elements = int(chunk_elements)
        self.register_buffer("kernel_points", kp.clone())
        self.weights = nn.Parameter(torch.empty(self.num_kernel_points, self.in_dim, self.out_dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """kaiming_uniform_(a=sqrt(5)) on the (K, Cin, Cout) tensor, as the reference (fan_in = Cin * Cout)."""
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def extra_repr(self) -> str:
        return (f"in_dim={self.in_dim}, out_dim={self.out_dim}, K={self.num_kernel_points}, "
                f"sigma={self.sigma:g}, normalize_by_neighbors={self.normalize_by_neighbors}")

    def influences(self, q_pts: Tensor, s_pts_padded: Tensor, neighb_inds: Tensor,
                   out: Tensor | None = None) -> Tensor:
        """Linear kernel influences of the neighbours of a chunk of queries.

        Args:
            q_pts: (c, 3) query points.
            s_pts_padded: (Ns + 1, 3) supports with the shadow point appended.
            neighb_inds: (c, H) int64 indices into ``s_pts_padded``.
            out: optional contiguous (c, H, K) buffer to write into (the result is its transposed view).

        Returns:
            (c, K, H) weights ``max(0, 1 - d / sigma)`` (a transposed view); no gradient (geometry and kernel
            points are fixed).
        """
        # index_select of the flat indices: ~3x faster than advanced indexing with the (c, H) matrix on CPU.
        rel = s_pts_padded.index_select(0, neighb_inds.reshape(-1)).view(*neighb_inds.shape, 3) - q_pts[:, None, :]
        kp = self.kernel_points.to(rel.dtype)
        # One GEMM gives |rel - kp|^2 = |rel|^2 - 2 rel.kp + |kp|^2 through augmented vectors [rel, |rel|^2, 1] and
        # [-2 kp, 1, |kp|^2]: ~2x faster than per-coordinate differences on the memory-bound (c, H, K) tensor.
        # Float32 cancellation costs < 1e-6 m^2 at conv radii of metres, far below any kernel extent.
        ones = rel.new_ones(rel.shape[:2] + (1,))
        lhs = torch.cat([rel, rel.square().sum(dim=2, keepdim=True), ones], dim=2)  # (c, H, 5)
        rhs = torch.cat([-2.0 * kp, kp.new_ones((len(kp), 1)), kp.square().sum(dim=1, keepdim=True)], dim=1)
        d = torch.matmul(lhs, rhs.t(), out=out).clamp_min_(0.0).sqrt_()  # (c, H, K)
        return torch.relu_(d.mul_(-1.0 / self.sigma).add_(1.0)).transpose(1, 2)

    def _cache_key(self, q_pts: Tensor, neighb_inds: Tensor) -> tuple:
        # Blocks that share kernel points, extent and geometry share influences (see HD2RegNet's kernel layout).
        return (q_pts.data_ptr(), tuple(q_pts.shape), neighb_inds.data_ptr(), tuple(neighb_inds.shape),
                self.sigma, tuple(self.kernel_points.flatten().tolist()))

    def forward(self, q_pts: Tensor, s_pts: Tensor, neighb_inds: Tensor, x: Tensor,
                cache: dict | None = None) -> Tensor:
        """
        Args:
            q_pts: (Nq, 3) float query points.
            s_pts: (Ns, 3) float support points (same frame).
            neighb_inds: (Nq, H) int64 indices into the supports; ``Ns`` is the shadow (no neighbour).
            x: (Ns, Cin) support features.
            cache: optional dict (one per pyramid) where influences are kept for other KPConvs with the same
                kernel points, extent and neighbourhoods; without it each call computes its own.

        Returns:
            (Nq, Cout) output features, on ``x``'s device and dtype.
        """
        if x.ndim != 2 or x.shape[1] != self.in_dim or len(x) != len(s_pts):
            raise ValueError(f"x must be ({len(s_pts)}, {self.in_dim}), got {tuple(x.shape)}")
        key = self._cache_key(q_pts, neighb_inds) if cache is not None else None  # before any copy below
        n_q, n_h = neighb_inds.shape
        neighb_inds = neighb_inds.to(device=x.device, dtype=torch.long)
        s_pad = torch.cat([s_pts.to(x.dtype), s_pts.new_full((1, 3), SHADOW_COORD, dtype=x.dtype)], dim=0)
        x_pad = torch.cat([x, x.new_zeros((1, self.in_dim))], dim=0)
        q_pts = q_pts.to(x.dtype)
        channels_first = self.in_dim <= CHANNELS_FIRST_MAX_CIN
        weights = self.weights.to(x.dtype)
        # Rows of the (K * Cin, Cout) matrix in the aggregation's order: (k, i) kernel-major, (i, k) channels-first.
        weights = (weights.transpose(0, 1) if channels_first else weights).reshape(
            self.num_kernel_points * self.in_dim, self.out_dim)
        if self.normalize_by_neighbors:
            # A neighbour counts when its feature row sums to > 0 (the shadow row is 0): identical to summing the
            # gathered (Nq, H, Cin) rows as the reference does, without materialising them.
            positive = x_pad.detach().sum(dim=1) > 0
            counts = positive.index_select(0, neighb_inds.reshape(-1)).view(n_q, n_h).sum(dim=1)
            counts = counts.clamp_min_(1).to(x.dtype)

        chunk = max(1, self.chunk_elements // max(1, n_h * max(self.in_dim, self.num_kernel_points)))
        if key is not None and key not in cache:
            # Filled chunk by chunk: the elementwise passes then stay in cache instead of streaming the whole
            # (Nq, K, H) tensor through memory several times.
            with torch.no_grad():
                buffer = x.new_empty((n_q, n_h, self.num_kernel_points))
                for i in range(0, n_q, chunk):
                    self.influences(q_pts[i:i + chunk], s_pad, neighb_inds[i:i + chunk], out=buffer[i:i + chunk])
                cache[key] = buffer.transpose(1, 2)
        outputs = []
        for start in range(0, n_q, chunk):
            inds = neighb_inds[start:start + chunk]
            if key is not None:
                w = cache[key][start:start + chunk]
            else:
                with torch.no_grad():
                    w = self.influences(q_pts[start:start + chunk], s_pad, inds)      # (c, K, H)
            feats = x_pad.index_select(0, inds.reshape(-1)).view(len(inds), n_h, self.in_dim)
            if channels_first:
                aggregated = torch.bmm(feats.transpose(1, 2), w.transpose(1, 2)).view(len(inds), -1)  # (c, Cin * K)
            else:
                aggregated = torch.bmm(w, feats).view(len(inds), -1)                  # (c, K * Cin)
            outputs.append(aggregated @ weights)                                      # (c, Cout)
        out = torch.cat(outputs, dim=0) if outputs else x.new_zeros((0, self.out_dim))
        if self.normalize_by_neighbors:
            out = out / counts[:, None]
        return out
