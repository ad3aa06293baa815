"""A sparse residual U-Net, the backbone of Contrastive Scene Contexts (Chapter 5), on :mod:`priors3d.nn.sparse`.

The layout follows the public code's Res16UNet (MinkowskiEngine): a 3 x 3 x 3 stem at full resolution,
four encoder levels (a stride-2 convolution, then BasicBlocks), four decoder levels (a stride-2 transposed
convolution back onto the encoder's sites, concatenated with that level's skip features, then BasicBlocks),
and a 1 x 1 x 1 projection of the last decoder features. ``planes`` and ``layers`` name the eight levels as
the public code does (encoder 1-4, decoder 5-8); Res16UNet34C is ``planes = (32, 64, 128, 256, 256, 128, 96,
96)``, ``layers = (2, 3, 4, 6, 2, 2, 2, 2)`` with a 32-channel stem. The defaults here are scaled for the CPU
(``docs/csc.md`` lists each reduction and its cost).
"""

from __future__ import annotations

import torch
from torch import nn

from ..validation import check_int
from .sparse import (SparseBatchNorm, SparseConv3d, SparseConvTranspose3d, SparseReLU, SparseTensor,
                     SubmanifoldConv3d)

__all__ = ["SparseBasicBlock", "SparseResUNet", "RES16UNET34C"]

#: The public code's Res16UNet34C: stem width, planes and blocks per level (encoder 1-4, decoder 5-8).
RES16UNET34C = {"stem": 32, "planes": (32, 64, 128, 256, 256, 128, 96, 96), "layers": (2, 3, 4, 6, 2, 2, 2, 2)}


def _conv_bn_relu(conv: nn.Module, channels: int, momentum: float) -> nn.Sequential:
    return nn.Sequential(conv, SparseBatchNorm(channels, momentum=momentum), SparseReLU())


class SparseBasicBlock(nn.Module):
    """ResNet's BasicBlock on sparse tensors: two submanifold 3 x 3 x 3 convolutions with BatchNorm, ReLU
    between them, the input added (through a 1 x 1 x 1 convolution and BatchNorm when the width changes),
    then ReLU.

    forward: SparseTensor (N, C_in) -> SparseTensor (N, C_out) on the same sites.
    """

    def __init__(self, in_channels: int, out_channels: int, momentum: float = 0.1):
        super().__init__()
        self.conv1 = SubmanifoldConv3d(in_channels, out_channels, 3)
        self.norm1 = SparseBatchNorm(out_channels, momentum=momentum)
        self.conv2 = SubmanifoldConv3d(out_channels, out_channels, 3)
        self.norm2 = SparseBatchNorm(out_channels, momentum=momentum)
        self.shortcut = None
        if in_channels != out_channels:
            self.shortcut = nn.Sequential(SubmanifoldConv3d(in_channels, out_channels, 1),
                                          SparseBatchNorm(out_channels, momentum=momentum))

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = torch.relu(self.norm1(self.conv1(x)).feats)
        y = self.norm2(self.conv2(x.with_feats(y))).feats
        identity = x.feats if self.shortcut is None else self.shortcut(x).feats
        return x.with_feats(torch.relu(y + identity))


def _blocks(in_channels: int, out_channels: int, count: int, momentum: float) -> nn.Sequential:
    return nn.Sequential(*[SparseBasicBlock(in_channels if i == 0 else out_channels, out_channels, momentum)
                           for i in range(count)])


class SparseResUNet(nn.Module):
    """Res16UNet-style sparse U-Net: per-site features at the input's resolution.

    Args:
        in_channels: input feature channels (3: RGB). out_channels: the projection's width (32 for
            pre-training, as the public code).
        stem: width of the full-resolution stem. planes, layers: width and BasicBlocks of the eight levels.
        normalize: L2-normalise the projected features (pre-training compares them by dot products).
        bn_momentum: BatchNorm momentum (torch convention; the public pre-training uses 0.05).

    forward: SparseTensor (N, in_channels) at stride 1 -> ``{"features": (N, planes[7]) penultimate
    features, "out": (N, out_channels) projection}``, rows in the input's order.
    """

    def __init__(self, in_channels: int = 3, out_channels: int = 32, stem: int = 16,
                 planes: tuple = (16, 32, 64, 64, 64, 48, 32, 32), layers: tuple = (1, 1, 1, 1, 1, 1, 1, 1),
                 normalize: bool = True, bn_momentum: float = 0.05):
        super().__init__()
        planes, layers = tuple(int(p) for p in planes), tuple(int(n) for n in layers)
        if len(planes) != 8 or len(layers) != 8:
            raise ValueError(f"planes and layers must name the 8 levels, got {len(planes)} and {len(layers)}")
        for name, value in [("in_channels", in_channels), ("out_channels", out_channels), ("stem", stem)] + \
                [(f"planes[{i}]", p) for i, p in enumerate(planes)]:
            check_int(name, value, 1)
        for i, n in enumerate(layers):
            check_int(f"layers[{i}]", n, 1)
        m = bn_momentum
        self.normalize = bool(normalize)
        self.stem = _conv_bn_relu(SubmanifoldConv3d(in_channels, stem, 3), stem, m)
        widths = [stem] + list(planes[:4])  # encoder outputs, finest first
        self.down = nn.ModuleList(_conv_bn_relu(SparseConv3d(widths[i], widths[i]), widths[i], m) for i in range(4))
        self.encoder = nn.ModuleList(_blocks(widths[i], widths[i + 1], layers[i], m) for i in range(4))
        self.up, self.decoder = nn.ModuleList(), nn.ModuleList()
        below = planes[3]
        for level in range(4):  # decoder levels 5..8, coarsest first
            width, skip = planes[4 + level], widths[3 - level]
            self.up.append(nn.ModuleList([SparseConvTranspose3d(below, width), SparseBatchNorm(width, momentum=m),
                                          SparseReLU()]))
            self.decoder.append(_blocks(width + skip, width, layers[4 + level], m))
            below = width
        self.project = SubmanifoldConv3d(planes[7], out_channels, 1, bias=True)

    def forward(self, x: SparseTensor) -> dict:
        if x.stride != 1:
            raise ValueError(f"the input must be at stride 1 (full resolution), got stride {x.stride}")
        skips = [self.stem(x)]
        h = skips[0]
        for down, blocks in zip(self.down, self.encoder):
            h = blocks(down(h))
            skips.append(h)
        for (transpose, norm, relu), blocks, skip in zip(self.up, self.decoder, reversed(skips[:-1])):
            h = relu(norm(transpose(h, skip)))
            h = blocks(skip.with_feats(torch.cat([h.feats, skip.feats], dim=1)))
        out = self.project(h).feats
        if self.normalize:
            out = nn.functional.normalize(out, dim=1)
        return {"features": h.feats, "out": out}
