"""Per-voxel instance masks: 3D-SIS's mask backbone, RevealNet's completion head, box-window crops and mask
targets (Sections 3.5.2, 3.5.4, 4.4.3).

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
equality. Boxes of the same object overlap (in training, the proposals matched to an object and the
object's own box), so :func:`merge_windows` first joins padded windows wherever one window around two of them
holds no more voxels than the two apart; each joint window is one backbone pass, and the values inside
each box stay those of the whole-volume pass. When the windows still hold more voxels than the volume,
:func:`box_mask_logits` runs the backbone once on the whole volume instead.

Box windows: a box (x0, y0, z0, x1, y1, z1) in voxel units covers the voxels ``floor(x0) .. ceil(x1) - 1``
per axis (those its interval touches), clipped to the volume.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .blocks import conv3d, norm3d, receptive_radius

__all__ = ["MaskBackbone", "CompletionHead", "box_window", "merge_windows", "box_logits", "box_mask_logits",
           "mask_targets"]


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


def _voxels(lo, hi) -> int:
    return math.prod(max(h - l, 0) for l, h in zip(lo, hi))


def merge_windows(windows) -> list[tuple[tuple, tuple, list[int]]]:
    """Join voxel windows ``[lo, hi)`` where one bounding window costs no more voxels than two apart.

    Args:
        windows: a sequence of ``(lo, hi)`` pairs of 3 ints.
    Returns:
        ``(lo, hi, members)`` regions: each region's window contains the windows of its ``members`` (indices
        into ``windows``, increasing), every index is in exactly one region, and no two regions could be
        joined by the rule (the union's bounding window holds at most as many voxels as the two regions).
    """
    regions = []
    for index, (lo, hi) in enumerate(windows):
        region = (tuple(lo), tuple(hi), [index])
        joined = True
        while joined:  # a grown region may now join others
            joined = False
            for k, (olo, ohi, members) in enumerate(regions):
                ulo = tuple(min(a, b) for a, b in zip(region[0], olo))
                uhi = tuple(max(a, b) for a, b in zip(region[1], ohi))
                if _voxels(ulo, uhi) <= _voxels(region[0], region[1]) + _voxels(olo, ohi):
                    region = (ulo, uhi, sorted(members + region[2]))
                    del regions[k]
                    joined = True
                    break
        regions.append(region)
    return regions


def box_logits(head: nn.Module, inputs, boxes, classes, context: int | None = None) -> list[tuple[tuple, torch.Tensor]]:
    """Per-box logits of a fully convolutional stride-1 ``head``, each box's class channel in its window.

    Args:
        head: a module ``head(*batched inputs) -> (1, K, x, y, z)`` with a ``radius`` (voxels of context
            each output reads on each side), e.g. :class:`MaskBackbone` or :class:`CompletionHead`.
        inputs: the head's inputs for one scan, each (C_i, X, Y, Z) or None (passed on as None).
        boxes: (R, 6) boxes in voxel units; classes: (R,) long channel (thing index) per box.
        context: voxels of input around each box window that the head sees. None (default) is
            ``head.radius``: the values inside each box are then exactly those of a whole-volume pass,
            and boxes are joined into :func:`merge_windows` regions (or one whole-volume pass when that
            is cheaper). A smaller value runs the head on each box's own window grown by ``context``
            (0: the box's crop alone, zero-padded by the convolutions, as RevealNet crops F5 by each box,
            Section 4.4.3); boxes are then never joined, so no box sees another's context.
    Returns:
        R pairs ``(lo, logits)``: the window start (3 ints) and (dx, dy, dz) logits over :func:`box_window`
        of the box (empty windows give an empty tensor).
    """
    reference = next(x for x in inputs if x is not None)
    shape = tuple(int(n) for n in reference.shape[1:])
    radius = int(head.radius)
    pad = radius if context is None else int(context)
    if not 0 <= pad <= radius:
        raise ValueError(f"context={context!r} must be None or an integer in [0, {radius}] (the head's radius)")
    inner = [box_window(box, shape) for box in boxes]
    out = [(lo, reference.new_zeros((0, 0, 0))) for lo, _ in inner]
    visible = [r for r, (lo, hi) in enumerate(inner) if all(h > l for l, h in zip(lo, hi))]
    windows = [box_window(boxes[r], shape, pad) for r in visible]
    if pad == radius:
        regions = merge_windows(windows)
        if sum(_voxels(lo, hi) for lo, hi, _ in regions) >= math.prod(shape):
            regions = [((0, 0, 0), shape, list(range(len(visible))))]  # one pass over the volume is cheaper
    else:
        regions = [(lo, hi, [m]) for m, (lo, hi) in enumerate(windows)]
    for rlo, rhi, members in regions:
        window = (slice(None),) + tuple(slice(a, b) for a, b in zip(rlo, rhi))
        logits = head(*[None if x is None else x[window][None] for x in inputs])[0]
        for m in members:
            r = visible[m]
            lo, hi = inner[r]
            out[r] = (lo, logits[(int(classes[r]),) + tuple(slice(l - o, h - o) for l, h, o in zip(lo, hi, rlo))])
    return out


def box_mask_logits(backbone: MaskBackbone, geometry, color, boxes, classes) -> list[tuple[tuple, torch.Tensor]]:
    """3D-SIS's mask logits of each box (Section 3.5.4): :func:`box_logits` of the mask backbone on the scan's
    geometry (G, X, Y, Z) and colour (C, X, Y, Z) or None, with the full context (whole-volume values)."""
    return box_logits(backbone, (geometry, color if backbone.color is not None else None), boxes, classes)


class CompletionHead(nn.Module):
    """RevealNet's instance completion head (Section 4.4.3, Table 4.11 mask11..mask15).

    Five 3D convolutions that keep the resolution, kernels 9, 7, 5, 3 (each with InstanceNorm and ReLU,
    ``width`` channels; 64 in Table 4.11) and 1, the last giving one complete-occupancy logit per class.

    forward: features (B, C, x, y, z) (a crop of F5) -> logits (B, K, x, y, z).
    """

    KERNELS = (9, 7, 5, 3)

    def __init__(self, in_channels: int, num_classes: int, width: int = 16, norm: str | None = "instance"):
        super().__init__()
        layers, channels = [], int(in_channels)
        for k in self.KERNELS:
            layers += [conv3d(channels, width, k), *norm3d(norm, width), nn.ReLU(inplace=True)]
            channels = width
        layers.append(conv3d(channels, num_classes, 1))
        self.layers = nn.Sequential(*layers)

    @property
    def radius(self) -> int:
        """Voxels of context each output reads on each side: 4 + 3 + 2 + 1 = 10."""
        return receptive_radius(self.layers)

    def forward(self, features):
        return self.layers(features)


def mask_targets(boxes, gt_boxes, matched_gt, instance) -> list[torch.Tensor]:
    """Binary mask targets for boxes matched to ground truth (Section 3.5.4).

    The target of a box matched to object g is object g's voxels inside both the box's window and the
    ground-truth box's window (the overlap of the two boxes), over the box's window.

    Args:
        boxes: (R, 6) voxel-unit boxes; gt_boxes: (G, 6); matched_gt: (R,) long index into gt_boxes (>= 0).
        instance: either an (X, Y, Z) long instance-id volume (object g = id g + 1; 3D-SIS's observed
            surface), or (G, X, Y, Z) bool per-instance masks, row g for object g (RevealNet's complete
            objects, which overlap and so cannot share one id volume).
    Returns:
        R float32 tensors of the shapes of the boxes' windows (as :func:`box_mask_logits`).
    """
    per_instance = instance.ndim == 4
    if instance.ndim not in (3, 4) or (per_instance and instance.shape[0] != len(gt_boxes)):
        raise ValueError(f"instance must be an (X, Y, Z) id volume or ({len(gt_boxes)}, X, Y, Z) per-instance masks, "
                         f"got shape {tuple(instance.shape)}")
    shape = instance.shape[-3:]
    targets = []
    for box, g in zip(boxes, matched_gt):
        lo, hi = box_window(box, shape)
        glo, ghi = box_window(gt_boxes[int(g)], shape)
        size = tuple(max(h - l, 0) for l, h in zip(lo, hi))
        target = torch.zeros(size, dtype=torch.float32, device=instance.device)
        ilo = tuple(max(a, b) for a, b in zip(lo, glo))
        ihi = tuple(min(a, b) for a, b in zip(hi, ghi))
        if all(h > l for l, h in zip(ilo, ihi)):
            window = tuple(slice(l, h) for l, h in zip(ilo, ihi))
            region = instance[int(g)][window] if per_instance else instance[window] == int(g) + 1
            target[tuple(slice(l - o, h - o) for l, h, o in zip(ilo, ihi, lo))] = region.float()
        targets.append(target)
    return targets
