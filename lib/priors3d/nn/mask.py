"""Per-voxel instance masks: the mask backbone, box-window crops and mask targets (Sections 3.5.2, 3.5.4).

The 3D-SIS mask branch is a separate, fully convolutional backbone at the input resolution (Table 3.8
mask_1..mask_6): geometry and back-projected colour features are each processed by two 3D convolutions,
concatenated, and processed by two more, then a 1x1x1 convolution gives one mask logit per class; the
mask of a detection is the channel of its class, cut out by its box. The colour path's first convolution
is 1x1x1 here: it maps the wide 2D-encoder features to the branch width before any 3x3x3 convolution,
which halved the cost of the mask branch on this CPU (0.8 s instead of 1.6 s per batch of two chunks).

Crops instead of the whole volume. Because every layer is a stride-1 convolution, the output inside a box
depends only on the input within ``radius`` voxels of it (:func:`priors3d.nn.blocks.receptive_radius`).
Running the backbone on the box's window padded by that radius therefore gives exactly the values a
whole-volume pass gives inside the box (zero padding at the volume border is the same in both), at a
fraction of the cost; the public 3D-SIS code also runs its mask network on input crops. A test checks the
equality. When the padded windows of a batch of boxes hold more voxels than the volume (many large
boxes, as in training), :func:`box_mask_logits` runs the backbone once on the whole volume instead.

Box windows: a box (x0, y0, z0, x1, y1, z1) in voxel units covers the voxels ``floor(x0) .. ceil(x1) - 1``
per axis (those its interval touches), clipped to the volume.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .blocks import conv3d, receptive_radius

__all__ = ["MaskBackbone", "box_window", "box_mask_logits", "mask_targets"]


class MaskBackbone(nn.Module):
    """Full-resolution mask network (Table 3.8 mask_1..mask_6, widths reduced).

    forward: geometry (B, G, X, Y, Z), color (B, C, X, Y, Z) or None -> logits (B, K, X, Y, Z).

    Args:
        geometry_channels: input channels of the geometry (2, :data:`priors3d.data.datasets.GEOMETRY_CHANNELS`).
        color_channels: channels of the back-projected colour features, 0 for geometry only.
        branch_width: channels of the two convolutions of each input branch (Table 3.8: 64).
        width: channels of the two convolutions after concatenation (Table 3.8: 64).
        num_classes: K mask channels, one per thing class.
    """

    def __init__(self, geometry_channels: int, color_channels: int, num_classes: int,
                 branch_width: int = 16, width: int = 32):
        super().__init__()
        self.color_channels = int(color_channels)

        self.geometry = nn.Sequential(conv3d(geometry_channels, branch_width), nn.ReLU(inplace=True),
                                      conv3d(branch_width, branch_width), nn.ReLU(inplace=True))
        self.color = None
        if color_channels > 0:  # 1x1x1 first: the features are wide, and this runs at full resolution
            self.color = nn.Sequential(conv3d(color_channels, branch_width, 1), nn.ReLU(inplace=True),
                                       conv3d(branch_width, branch_width), nn.ReLU(inplace=True))
        joined = branch_width * (2 if self.color is not None else 1)
        self.joint = nn.Sequential(conv3d(joined, width), nn.ReLU(inplace=True),
                                   conv3d(width, width), nn.ReLU(inplace=True),
                                   conv3d(width, num_classes, 1))

    @property
    def radius(self) -> int:
        """Voxels of context each output voxel reads on each side (the wider of the two input paths)."""
        branch = max(receptive_radius(b) for b in (self.geometry, self.color) if b is not None)
        return branch + receptive_radius(self.joint)

    def forward(self, geometry, color=None):
        x = self.geometry(geometry)
        if self.color is not None:
            if color is None:
                raise ValueError("this MaskBackbone was built with colour features; pass color (B, C, X, Y, Z)")
            x = torch.cat([x, self.color(color)], dim=1)
        return self.joint(x)


def box_window(box, shape, pad: int = 0) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Voxel window ``[lo, hi)`` touched by a box (voxel units), grown by ``pad`` and clipped to ``shape``."""
    b = [float(v) for v in box]
    lo = tuple(max(math.floor(b[d]) - pad, 0) for d in range(3))
    hi = tuple(min(math.ceil(b[d + 3]) + pad, int(shape[d])) for d in range(3))
    return lo, hi


def box_mask_logits(backbone: MaskBackbone, geometry, color, boxes, classes) -> list[tuple[tuple, torch.Tensor]]:
    """Mask logits of each box, in its window, from its class's channel (Section 3.5.4).

    Args:
        backbone: a :class:`MaskBackbone`.
        geometry: (G, X, Y, Z) one scan's geometry input; color: (C, X, Y, Z) or None.
        boxes: (R, 6) boxes in voxel units; classes: (R,) long channel (thing index) per box.
    Returns:
        R pairs ``(lo, logits)``: the window start (3 ints) and (dx, dy, dz) logits over
        :func:`box_window` of the box (empty windows give an empty tensor).
    """
    shape = geometry.shape[1:]
    pad = backbone.radius
    if color is None or backbone.color is None:
        color = None
    windows = [(box_window(box, shape), box_window(box, shape, pad)) for box in boxes]
    padded_voxels = sum(math.prod(h - l for l, h in zip(plo, phi)) for _, (plo, phi) in windows)
    whole = None
    if padded_voxels >= math.prod(shape):  # one pass over the volume is cheaper, and equal inside the boxes
        whole = backbone(geometry[None], None if color is None else color[None])[0]
    out = []
    for ((lo, hi), (plo, phi)), cls in zip(windows, classes):
        if any(h <= l for l, h in zip(lo, hi)):
            out.append((lo, geometry.new_zeros((0, 0, 0))))
            continue
        if whole is not None:
            out.append((lo, whole[(int(cls),) + tuple(slice(l, h) for l, h in zip(lo, hi))]))
            continue
        window = tuple(slice(a, b) for a, b in zip(plo, phi))
        g = geometry[(slice(None),) + window][None]
        c = None if color is None else color[(slice(None),) + window][None]
        logits = backbone(g, c)[0, int(cls)]
        inner = tuple(slice(l - p, h - p) for l, h, p in zip(lo, hi, plo))
        out.append((lo, logits[inner]))
    return out


def mask_targets(boxes, gt_boxes, matched_gt, instance) -> list[torch.Tensor]:
    """Binary mask targets for boxes matched to ground truth (Section 3.5.4).

    The target of a box matched to object g is object g's voxels (``instance == g + 1``) inside both the
    box's window and the ground-truth box's window (the overlap of the two boxes), over the box's window.

    Args:
        boxes: (R, 6) voxel-unit boxes; gt_boxes: (G, 6); matched_gt: (R,) long index into gt_boxes (>= 0);
        instance: (X, Y, Z) long instance ids, object g = id g + 1.
    Returns:
        R float32 tensors of the shapes of the boxes' windows (as :func:`box_mask_logits`).
    """
    shape = instance.shape
    targets = []
    for box, g in zip(boxes, matched_gt):
        lo, hi = box_window(box, shape)
        glo, ghi = box_window(gt_boxes[int(g)], shape)
        size = tuple(max(h - l, 0) for l, h in zip(lo, hi))
        target = torch.zeros(size, dtype=torch.float32, device=instance.device)
        ilo = tuple(max(a, b) for a, b in zip(lo, glo))
        ihi = tuple(min(a, b) for a, b in zip(hi, ghi))
        if all(h > l for l, h in zip(ilo, ihi)):
            region = instance[tuple(slice(l, h) for l, h in zip(ilo, ihi))] == int(g) + 1
            target[tuple(slice(l - o, h - o) for l, h, o in zip(ilo, ihi, lo))] = region.float()
        targets.append(target)
    return targets
