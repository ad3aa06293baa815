"""The 2D colour encoder whose features 3D-SIS back-projects into the voxel grid (Section 3.5.1).

3D-SIS does not give each voxel a raw RGB value: the images have far more pixels than the grid has
voxels, so it first summarises colour with a 2D network and back-projects that network's *features*.
The network is the encoder of ENet (Paszke et al., 2016), pre-trained on 2D semantic segmentation and
then frozen (Section 3.5.1; the public 3D-SIS code freezes it as well). ENet's encoder is:

* an **initial block**: a 3x3 stride-2 convolution concatenated with a 2x2 max-pool of the input
  (13 + 3 = 16 channels), which halves the resolution at almost no cost;
* **stage 1**: a *downsampling bottleneck* (stride 2) and regular bottlenecks;
* **stage 2**: a downsampling bottleneck and a mix of regular, *dilated* (atrous) and *asymmetric*
  (5x1 then 1x5) bottlenecks, which widen the receptive field without losing resolution.

Every bottleneck is a residual unit: 1x1 projection to a quarter of the channels, the main
convolution, 1x1 expansion back, spatial dropout, added to the shortcut; BatchNorm (eps 1e-3, as the
reference) and PReLU after each convolution. The encoder's **output stride is 8**: the dissertation's
256 x 328 images give a 32 x 41 feature map with 128 channels, the map that is back-projected.

Scaled down for a laptop CPU (see :data:`DEFAULT_WIDTHS`, :data:`DEFAULT_STAGE2`): channel widths
(16, 32, 64) instead of (16, 64, 128), two regular bottlenecks in stage 1 instead of four, and one
stage of eight bottlenecks at stride 8 instead of ENet's two (stages 2 and 3). The dilations stop at 8
because the compact preset's 192 x 144 images give a 24 x 18 feature map, on which a dilation of 16
would reach beyond the image from almost every position. With these settings one training step on a
batch of 16 images of 192 x 144 takes about 0.2 s on two CPU cores (see the report in
:mod:`priors3d.train.enet`).

Odd image sizes: each stride-2 step rounds up (replicate padding on the bottom / right), so an
H x W image gives a ``ceil(ceil(ceil(H / 2) / 2) / 2)`` = ``ceil(H / 8)`` by ``ceil(W / 8)`` map.
"""

from __future__ import annotations

import math
import re

import torch
import torch.nn.functional as F
from torch import nn

from ..validation import check_int

__all__ = [
    "COLOR_MEAN",
    "COLOR_STD",
    "DEFAULT_WIDTHS",
    "DEFAULT_STAGE2",
    "OUTPUT_STRIDE",
    "BN_EPS",
    "ENetEncoder",
]

#: Per-channel RGB mean and standard deviation of the images in [0, 1], measured over all 6400 frames
#: of the compact synthetic training split (``make-data --preset compact --seed 0``, 160 scans x 40
#: frames). Fixed constants, so a trained encoder never depends on the data it is later applied to.
COLOR_MEAN = (0.654, 0.598, 0.540)
COLOR_STD = (0.220, 0.243, 0.265)
#: Channels after the initial block, stage 1 and stage 2 (ENet and the dissertation: 16, 64, 128).
DEFAULT_WIDTHS = (16, 32, 64)
#: Stage-2 bottlenecks in order: "regular", "dilatedN" (3x3 with dilation N), "asymmetricK"
#: (Kx1 then 1xK). ENet's stage 2 is regular, dilated 2, asymmetric 5, dilated 4, regular, dilated 8,
#: asymmetric 5, dilated 16; we end with dilation 2 instead of 16 (see the module docstring).
DEFAULT_STAGE2 = ("regular", "dilated2", "asymmetric5", "dilated4", "regular", "dilated8", "asymmetric5",
                  "dilated2")
OUTPUT_STRIDE = 8
BN_EPS = 1e-3
_KIND = re.compile(r"^(regular|dilated(\d+)|asymmetric(\d+))$")


def _bn_prelu(channels: int) -> list[nn.Module]:
    return [nn.BatchNorm2d(channels, eps=BN_EPS), nn.PReLU(channels)]


def _pad_even(x: torch.Tensor) -> torch.Tensor:
    """Replicate-pad the bottom row / right column of an odd-sized map so stride 2 rounds up."""
    pad_h, pad_w = x.shape[-2] % 2, x.shape[-1] % 2
    return F.pad(x, (0, pad_w, 0, pad_h), mode="replicate") if pad_h or pad_w else x


class InitialBlock(nn.Module):
    """ENet's initial block: 3x3 stride-2 conv (``out - in`` channels) concatenated with a 2x2 max-pool.

    forward: (B, C_in, H, W) float -> (B, C_out, ceil(H / 2), ceil(W / 2)).
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels - in_channels, 3, stride=2, padding=1, bias=False)
        self.pool = nn.MaxPool2d(2, 2)
        self.out = nn.Sequential(*_bn_prelu(out_channels))

    def forward(self, x):
        x = _pad_even(x)
        return self.out(torch.cat([self.conv(x), self.pool(x)], 1))


class Bottleneck(nn.Module):
    """ENet's residual bottleneck: 1x1 (or 2x2 stride 2) projection, main conv, 1x1 expansion, dropout.

    ``kind`` is "regular" (3x3), "dilatedN" (3x3 with dilation N), "asymmetricK" (Kx1 then 1xK) or
    "downsample" (stride 2; the shortcut is a 2x2 max-pool zero-padded to ``out_channels`` channels).
    forward: (B, C_in, H, W) -> (B, C_out, H, W), or (B, C_out, ceil(H / 2), ceil(W / 2)) when
    downsampling. Internal width ``out_channels // 4`` (ENet's projection ratio).
    """

    def __init__(self, in_channels: int, out_channels: int, kind: str = "regular", dropout: float = 0.0):
        super().__init__()
        self.downsample = kind == "downsample"
        if not self.downsample and in_channels != out_channels:
            raise ValueError(f"a {kind!r} bottleneck keeps its width: in_channels={in_channels} must equal "
                             f"out_channels={out_channels}")
        mid = max(out_channels // 4, 1)
        if self.downsample:
            project = nn.Conv2d(in_channels, mid, 2, stride=2, bias=False)
            main: list[nn.Module] = [nn.Conv2d(mid, mid, 3, padding=1, bias=False)]
        else:
            project = nn.Conv2d(in_channels, mid, 1, bias=False)
            match = _KIND.match(kind)
            if match is None:
                raise ValueError(f"kind={kind!r} must be 'downsample', 'regular', 'dilatedN' or 'asymmetricK'")
            if match.group(3):  # asymmetric: K x 1 then 1 x K
                k = int(match.group(3))
                if k < 3 or k % 2 == 0:
                    raise ValueError(f"kind={kind!r}: the asymmetric kernel must be odd and >= 3")
                main = [nn.Conv2d(mid, mid, (k, 1), padding=(k // 2, 0), bias=False),
                        nn.Conv2d(mid, mid, (1, k), padding=(0, k // 2), bias=False)]
            else:
                d = int(match.group(2) or 1)
                if d < 1:
                    raise ValueError(f"kind={kind!r}: the dilation must be >= 1")
                main = [nn.Conv2d(mid, mid, 3, padding=d, dilation=d, bias=False)]
        self.extension = nn.Sequential(
            project, *_bn_prelu(mid),
            *main, *_bn_prelu(mid),
            nn.Conv2d(mid, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels, eps=BN_EPS),
            nn.Dropout2d(dropout),
        )
        self.pool = nn.MaxPool2d(2, 2) if self.downsample else None
        self.extra_channels = out_channels - in_channels
        self.act = nn.PReLU(out_channels)

    def forward(self, x):
        if self.downsample:
            x = _pad_even(x)
            shortcut = self.pool(x)
            if self.extra_channels:
                shortcut = F.pad(shortcut, (0, 0, 0, 0, 0, self.extra_channels))
        else:
            shortcut = x
        return self.act(shortcut + self.extension(x))


class ENetEncoder(nn.Module):
    """ENet-style encoder with a 1x1 segmentation classifier (Section 3.5.1; reference 1.13).

    Args:
        in_channels: image channels (3 for RGB).
        widths: (initial, stage 1, stage 2) channel widths, increasing; ``widths[-1]`` is
            :attr:`feature_channels`, the width 3D-SIS back-projects. Default (16, 32, 64); ENet and the
            dissertation use (16, 64, 128).
        num_classes: K classifier outputs; default 11 = void + wall + floor + 8 things
            (:mod:`priors3d.classes`). Class 0 (void) is ignored by the loss and never predicted by
            :meth:`predict`.
        stage1_blocks: regular bottlenecks after stage 1's downsampling (ENet: 4; default 2).
        stage2: the stage-2 bottleneck kinds after its downsampling (see :data:`DEFAULT_STAGE2`).
        dropout: (stage 1, stage 2) spatial-dropout rates; ENet uses (0.01, 0.1).

    Input images are normalised float tensors, the output of :meth:`normalize`.
    """

    def __init__(self, in_channels: int = 3, widths=DEFAULT_WIDTHS, num_classes: int = 11,
                 stage1_blocks: int = 2, stage2=DEFAULT_STAGE2, dropout=(0.01, 0.1)):
        super().__init__()
        in_channels = check_int("in_channels", in_channels, 1)
        num_classes = check_int("num_classes", num_classes, 1)
        widths = tuple(widths)
        if len(widths) != 3 or not all(isinstance(w, int) and not isinstance(w, bool) for w in widths) \
                or not in_channels < widths[0] <= widths[1] <= widths[2]:
            raise ValueError(f"widths={widths!r} must be 3 increasing integers, the first larger than "
                             f"in_channels={in_channels}")
        if isinstance(stage1_blocks, bool) or not isinstance(stage1_blocks, int) or stage1_blocks < 0:
            raise ValueError(f"stage1_blocks={stage1_blocks!r} must be a non-negative integer")
        stage2 = tuple(stage2)
        for kind in stage2:
            if not isinstance(kind, str) or _KIND.match(kind) is None:
                raise ValueError(f"stage2 entry {kind!r} must be 'regular', 'dilatedN' or 'asymmetricK'")
        dropout = tuple(float(p) for p in dropout)
        if len(dropout) != 2 or not all(0.0 <= p < 1.0 for p in dropout):
            raise ValueError(f"dropout={dropout!r} must be two rates in [0, 1)")
        self._config = {"in_channels": in_channels, "widths": list(widths), "num_classes": num_classes,
                        "stage1_blocks": stage1_blocks, "stage2": list(stage2), "dropout": list(dropout)}
        w0, w1, w2 = widths
        self.initial = InitialBlock(in_channels, w0)
        self.stage1 = nn.Sequential(Bottleneck(w0, w1, "downsample", dropout[0]),
                                    *[Bottleneck(w1, w1, "regular", dropout[0]) for _ in range(stage1_blocks)])
        self.stage2 = nn.Sequential(Bottleneck(w1, w2, "downsample", dropout[1]),
                                    *[Bottleneck(w2, w2, kind, dropout[1]) for kind in stage2])
        self.classifier = nn.Conv2d(w2, num_classes, 1)
        self.register_buffer("mean", torch.tensor(COLOR_MEAN, dtype=torch.float32).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(COLOR_STD, dtype=torch.float32).view(1, 3, 1, 1),
                             persistent=False)

    # --- configuration ---------------------------------------------------------------------------
    @property
    def feature_channels(self) -> int:
        """C, the channels of :meth:`features` (``widths[-1]``)."""
        return self._config["widths"][-1]

    @property
    def num_classes(self) -> int:
        """K, the classifier's outputs."""
        return self._config["num_classes"]

    def config(self) -> dict:
        """The constructor arguments as plain JSON types; ``ENetEncoder(**enc.config())`` rebuilds it."""
        return {k: list(v) if isinstance(v, list) else v for k, v in self._config.items()}

    @staticmethod
    def feature_size(height: int, width: int) -> tuple[int, int]:
        """(ceil(H / 8), ceil(W / 8)): the spatial size of the feature map of an H x W image."""
        return math.ceil(height / OUTPUT_STRIDE), math.ceil(width / OUTPUT_STRIDE)

    # --- input ---------------------------------------------------------------------------------------
    def normalize(self, images) -> torch.Tensor:
        """Images -> the network's input, ``(rgb - COLOR_MEAN) / COLOR_STD`` per channel.

        Args:
            images: uint8 (B, H, W, 3) or (H, W, 3) colour images (numpy or torch, channels last, as
                :class:`~priors3d.data.scan.Scan` stores them), or a float tensor (B, 3, H, W) in [0, 1].
        Returns:
            (B, 3, H, W) float32 on the module's device.
        """
        x = torch.as_tensor(images)
        if x.dtype == torch.uint8:
            if x.ndim == 3:
                x = x[None]
            if x.ndim != 4 or x.shape[-1] != 3:
                raise ValueError(f"images: uint8 images must be (B, H, W, 3) or (H, W, 3), got {tuple(x.shape)}")
            x = x.to(self.mean.device).permute(0, 3, 1, 2).float().div_(255.0)
        elif x.is_floating_point():
            if x.ndim != 4 or x.shape[1] != 3:
                raise ValueError(f"images: float images must be (B, 3, H, W) in [0, 1], got {tuple(x.shape)}")
            x = x.to(self.mean.device, torch.float32)
        else:
            raise ValueError(f"images must be uint8 (B, H, W, 3) or float (B, 3, H, W), got dtype {x.dtype}")
        return (x - self.mean) / self.std

    def _check(self, images: torch.Tensor) -> None:
        if not isinstance(images, torch.Tensor) or not images.is_floating_point() or images.ndim != 4 \
                or images.shape[1] != self._config["in_channels"]:
            got = f"{type(images).__name__} {tuple(getattr(images, 'shape', ()))} {getattr(images, 'dtype', '')}"
            raise ValueError(f"images must be a float tensor (B, {self._config['in_channels']}, H, W), the "
                             f"output of normalize(); got {got}")

    # --- forward -------------------------------------------------------------------------------------
    def features(self, images: torch.Tensor) -> torch.Tensor:
        """The encoder's features, the map 3D-SIS back-projects (Section 3.5.1).

        Args:
            images: (B, 3, H, W) float, normalised (:meth:`normalize`).
        Returns:
            (B, C, ceil(H / 8), ceil(W / 8)) float, C = :attr:`feature_channels`.
        """
        self._check(images)
        return self.stage2(self.stage1(self.initial(images)))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features and per-pixel class logits.

        Args:
            images: (B, 3, H, W) float, normalised (:meth:`normalize`).
        Returns:
            features (B, C, ceil(H / 8), ceil(W / 8)) and logits (B, K, H, W): the 1x1 classifier on the
            features, bilinearly upsampled (align_corners=False) to the input size.
        """
        feats = self.features(images)
        logits = F.interpolate(self.classifier(feats), size=images.shape[-2:], mode="bilinear",
                               align_corners=False)
        return feats, logits

    @torch.no_grad()
    def predict(self, images: torch.Tensor) -> torch.Tensor:
        """Per-pixel semantic ids: argmax over classes 1..K-1 (void, class 0, is never predicted).

        Call it in eval mode (``model.eval()``), or BatchNorm normalises with the batch's statistics.

        Args:
            images: (B, 3, H, W) float, normalised. Returns: (B, H, W) int64 ids in [1, K).
        """
        return self(images)[1][:, 1:].argmax(1) + 1
