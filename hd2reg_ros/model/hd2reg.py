"""The HD2Reg network: KPConv-FCN encoder, overlap attention, high-level decoder and the low-level branch.

Outputs per layer-0 point of the stacked pair (the head layout of the released HD2Reg code):
- F^L ``f_low`` (N, 32) unit: low-level descriptor from [up(encoder block 4), encoder block 1] -> unary 3f -> 33
  (with norm and LeakyReLU, as the released code), channel 32 -> S^L ``s_low`` = sigmoid.
- F^H ``f_high`` (N, 32) unit, O ``overlap`` = sigmoid(ch 32), S^H ``s_high`` = sigmoid(ch 33): the Predator decoder
  with the finest skip removed (last unary 64 -> 34).
NaN/Inf outputs are replaced by 0, as the reference does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ..config import ModelConfig
from .attention import OverlapAttention
from .blocks import LastUnaryBlock, ResnetBottleneckBlock, SimpleBlock, UnaryBlock, nearest_upsample
from .kernel_points import scaled_kernel_points
from .pyramid import Pyramid, layer_radius, layer_voxel

OUTPUT_KEYS = ("f_low", "f_high", "s_low", "s_high", "overlap")


def encoder_plan(f: int) -> list[tuple[str, int, int, int]]:
    """(block kind, layer, in_dim, out_dim) of the 11 encoder blocks for width knob f (reference: f = 128)."""
    return [("simple", 0, 1, f), ("resnetb", 0, f // 2, f), ("resnetb_strided", 0, f, f),
            ("resnetb", 1, f, 2 * f), ("resnetb", 1, 2 * f, 2 * f), ("resnetb_strided", 1, 2 * f, 2 * f),
            ("resnetb", 2, 2 * f, 4 * f), ("resnetb", 2, 4 * f, 4 * f), ("resnetb_strided", 2, 4 * f, 4 * f),
            ("resnetb", 3, 4 * f, 8 * f), ("resnetb", 3, 8 * f, 8 * f)]


# Skip features are the outputs of these encoder blocks (just before the strided ones).
SKIP_BLOCKS = (1, 4, 7)


class HD2RegNet(nn.Module):
    """forward(pyramid, features (N0, 1)) -> dict of F^L, F^H, S^L, S^H, O on layer 0 (see module docstring)."""

    def __init__(self, config: ModelConfig, kernel_points: bool = True):
        """kernel_points=False leaves the kernel-point buffers zero: for a model whose state dict (which holds
        them) is loaded next, the dispositions' optimisation (~0.2 s with its scipy import) is skipped."""
        super().__init__()
        if config.num_layers != 4:
            raise ValueError("the HD2Reg block list is defined for 4 pyramid layers")
        self.config = config
        f, d = config.first_feats_dim, config.final_feats_dim
        blocks = []
        for kind, layer, cin, cout in encoder_plan(f):
            # One kernel disposition per layer (the reference draws one per block): blocks of a layer then share
            # their influence tensors through the pyramid's cache, which halves the cost of the finest layer.
            kp = scaled_kernel_points(layer_radius(layer, config.first_voxel, config.conv_radius),
                                      seed=config.kernel_seed + layer, num_points=config.num_kernel_points) \
                if kernel_points else torch.zeros(config.num_kernel_points, 3)
            sigma = config.kp_extent * layer_voxel(layer, config.first_voxel)
            if kind == "simple":
                blocks.append(SimpleBlock(cin, cout, kp, sigma, config.norm))
            else:
                blocks.append(ResnetBottleneckBlock(cin, cout, kp, sigma, config.norm,
                                                    strided=kind.endswith("strided")))
        self.encoder = nn.ModuleList(blocks)
        self._layers = [layer for _, layer, _, _ in encoder_plan(f)]

        g = config.gnn_feats_dim
        self.attention = OverlapAttention(8 * f, g, k=config.dgcnn_k, heads=config.num_heads)
        d1 = (g + 2) // 2
        d2 = d1 // 2
        self.decoder2 = UnaryBlock(g + 2 + 4 * f, d1, config.norm)  # layer 3 -> 2, with the 4f skip
        self.decoder1 = UnaryBlock(d1 + 2 * f, d2, config.norm)  # layer 2 -> 1, with the 2f skip
        self.decoder0 = LastUnaryBlock(d2, d + 2)  # layer 1 -> 0, finest skip removed (HD2Reg)
        self.low_branch = UnaryBlock(2 * f + f, d + 1, config.norm)  # [up(block 4), block 1] -> F^L, S^L

    @property
    def encoder_is_per_cloud(self) -> bool:
        """True when a cloud's encoder features do not depend on its partner (not the stacked instance norm),
        so :meth:`encode` may run on a single-cloud pyramid and :func:`stack_encodings` joins two of them."""
        return self.config.norm != "instance" and not (self.training and self.config.norm == "batch")

    def encode(self, pyramid: Pyramid, features: Tensor | None = None) -> Encoding:
        """The KPConv encoder on a pyramid of one or more stacked clouds; features (N0, 1), ones when None."""
        x = features if features is not None else pyramid.points[0].new_ones((pyramid.num_points(0), 1))
        skips = []
        for i, (block, layer) in enumerate(zip(self.encoder, self._layers)):
            x = block(x, pyramid, layer)
            if i in SKIP_BLOCKS:
                skips.append(x)
        return Encoding(skip0=skips[0], skip1=skips[1], skip2=skips[2], coarse=x)

    def decode(self, pyramid: Pyramid, encoding: Encoding, detach_detectors: bool = False) -> dict[str, Tensor]:
        """Overlap attention and both decoders on the pair pyramid [src; tgt] and its encoding.

        ``detach_detectors``: S^L and S^H are computed from detached inputs (same values), so the ranking loss
        trains the saliency rows of the output heads only and cannot pull the shared descriptor features.
        """
        pts3 = pyramid.points[3]
        ns3 = pyramid.lengths[3][0]
        x0, x1, x2, x = encoding.skip0, encoding.skip1, encoding.skip2, encoding.coarse
        x = self.attention(pts3[:ns3], pts3[ns3:], x[:ns3], x[ns3:])  # (N3, g + 2)

        x = self.decoder2(torch.cat([nearest_upsample(x, pyramid.upsamples[2]), x2], dim=1), pyramid, 2)
        x = self.decoder1(torch.cat([nearest_upsample(x, pyramid.upsamples[1]), x1], dim=1), pyramid, 1)
        high_in = nearest_upsample(x, pyramid.upsamples[0])
        low_in = torch.cat([nearest_upsample(x1, pyramid.upsamples[0]), x0], dim=1)
        high = self.decoder0(high_in)
        low = self.low_branch(low_in, pyramid, 0)

        d = self.config.final_feats_dim
        s_low_logit, s_high_logit = low[:, d], high[:, d + 1]
        if detach_detectors:
            s_high_logit = high_in.detach() @ self.decoder0.mlp.weight[d + 1]
            s_low_logit = self.low_branch(low_in.detach(), pyramid, 0)[:, d]
        out = {
            "f_low": F.normalize(low[:, :d], p=2, dim=1),
            "s_low": torch.sigmoid(s_low_logit),
            "f_high": F.normalize(high[:, :d], p=2, dim=1),
            "overlap": torch.sigmoid(high[:, d]),
            "s_high": torch.sigmoid(s_high_logit),
        }
        return {k: torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) for k, v in out.items()}

    def forward(self, pyramid: Pyramid, features: Tensor | None = None,
                detach_detectors: bool = False) -> dict[str, Tensor]:
        """pyramid: stacked src+tgt; features: (N0, 1) input features (ones when None)."""
        return self.decode(pyramid, self.encode(pyramid, features), detach_detectors)


@dataclass
class Encoding:
    """Encoder outputs of stacked clouds: the three skip features (layers 0, 1, 2) and the coarse layer 3."""

    skip0: Tensor
    skip1: Tensor
    skip2: Tensor
    coarse: Tensor


def stack_encodings(src: Encoding, tgt: Encoding) -> Encoding:
    """[src; tgt] of two single-cloud encodings, matching :func:`~hd2reg_ros.model.pyramid.stack_pyramids`."""
    return Encoding(*(torch.cat([a, b], dim=0) for a, b in
                      ((src.skip0, tgt.skip0), (src.skip1, tgt.skip1), (src.skip2, tgt.skip2),
                       (src.coarse, tgt.coarse))))


def parameter_count(model: nn.Module) -> int:
    """Trainable parameters (kernel points are buffers, so they are not counted)."""
    return sum(p.numel() for p in model.parameters())
