"""The decoupled baselines of RevealNet's Tables 4.1 / 4.2: scene completion then instance segmentation
(*SC + IS*), and instance segmentation then shape completion (*IS + SC*), at our scale.

- :class:`SceneCompletionNet` (the ScanComplete role): a dense encoder-decoder on the partial scan's
  geometry that predicts where the complete objects are (one occupancy logit per voxel). It is RevealNet's
  backbone (:class:`~priors3d.models.revealnet.RevealNetBackbone`, without colour) trained on its proxy
  target alone, so the two differ only in what they are trained for.
- :class:`ShapeCompletionNet` (the 3D-EPN role): a small encoder-decoder on one object's crop (the scan's
  geometry and the object's observed mask) that predicts the object's complete occupancy in the crop.
- :class:`SceneThenInstances` and :class:`InstancesThenShapes` chain them with a trained 3D-SIS model and
  expose ``predict(sample, with_masks=True)``, so :func:`~priors3d.eval.detection.evaluate_completion`
  scores them like RevealNet.

How the 3D-SIS part is obtained is a choice of the baselines; both apply the trained 3D-SIS of the main job
unchanged (``docs/revealnet.md`` says why).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from ..data.datasets import GEOMETRY_CHANNELS, DetectionSample, pad_geometry, padded_shape
from ..io import JsonConfig
from ..nn.blocks import Bottleneck3d, norm3d
from ..nn.mask import box_window
from .revealnet import Completions, RevealNetBackbone, RevealNetConfig, proxy_target

__all__ = ["SceneCompletionNet", "ShapeCompletionNet", "ShapeCompletionConfig", "ObjectCrop", "object_crop",
           "completed_sample", "SceneThenInstances", "InstancesThenShapes"]


class SceneCompletionNet(nn.Module):
    """Complete object occupancy of a whole scan: RevealNet's backbone on geometry only, its proxy output.

    forward: geometry (B, 2, X, Y, Z), X, Y, Z multiples of the backbone's stride -> logits (B, 1, X, Y, Z).
    """

    def __init__(self, config: RevealNetConfig):
        super().__init__()
        if config.use_color:
            raise ValueError("SceneCompletionNet reads geometry only: pass a RevealNetConfig with use_color=False")
        self.config = config
        self.backbone = RevealNetBackbone(config)

    def forward(self, geometry):
        return self.backbone(geometry)["proxy"]

    def losses(self, samples, stage: str = "scene", generator=None) -> dict:
        """``loss_scene``: BCE of the occupancy logits against the union of the complete objects
        (:func:`~priors3d.models.revealnet.proxy_target`) on chunks of one shape (padded to the stride here)."""
        samples = [samples] if isinstance(samples, DetectionSample) else list(samples)
        shapes = {tuple(s.geometry.shape[1:]) for s in samples}
        if len(shapes) != 1:
            raise ValueError(f"samples must share one volume shape to be batched, got {sorted(shapes)}")
        target_shape = padded_shape(shapes.pop(), self.backbone.stride)
        samples = [s.padded(target_shape) for s in samples]
        logits = self(torch.stack([s.geometry for s in samples]))
        return {"loss_scene": nn.functional.binary_cross_entropy_with_logits(logits, proxy_target(samples))}

    @torch.no_grad()
    def occupancy(self, geometry) -> torch.Tensor:
        """(X, Y, Z) probability of complete object geometry for one scan's geometry (2, X, Y, Z) of any size."""
        shape = tuple(geometry.shape[1:])
        x = pad_geometry(geometry, padded_shape(shape, self.backbone.stride))
        was_training = self.training
        self.eval()
        try:
            return torch.sigmoid(self(x[None]))[0, 0, :shape[0], :shape[1], :shape[2]]
        finally:
            self.train(was_training)


@dataclass
class ShapeCompletionConfig(JsonConfig):
    """Widths of :class:`ShapeCompletionNet` and the crop it reads (``margin`` voxels around the box)."""

    widths: tuple = (16, 32)
    norm: str = "instance"
    margin: int = 2


def _block(conv: nn.Module, norm: str, width: int) -> nn.Sequential:
    return nn.Sequential(conv, *norm3d(norm, width), nn.ReLU(inplace=True), Bottleneck3d(width, norm=norm))


class ShapeCompletionNet(nn.Module):
    """One object's complete occupancy from its crop (3D-EPN's role at our scale): two stride-2 encoder
    blocks, two transposed-convolution decoder blocks with a skip connection, a 1x1x1 output.

    forward: crop (B, 3, x, y, z) (geometry channels and the object's observed mask), x, y, z multiples of 4
    -> logits (B, 1, x, y, z).
    """

    STRIDE = 4

    def __init__(self, config: ShapeCompletionConfig | None = None):
        super().__init__()
        self.config = config or ShapeCompletionConfig()
        w1, w2 = self.config.widths
        n = self.config.norm
        self.down1 = _block(nn.Conv3d(GEOMETRY_CHANNELS + 1, w1, 2, stride=2), n, w1)
        self.down2 = _block(nn.Conv3d(w1, w2, 2, stride=2), n, w2)
        self.up2 = _block(nn.ConvTranspose3d(w2, w1, 2, stride=2), n, w1)
        self.up1 = _block(nn.ConvTranspose3d(2 * w1, w1, 2, stride=2), n, w1)
        self.out = nn.Conv3d(w1, 1, 1)

    def losses(self, items, stage: str = "shape", generator=None) -> dict:
        """``loss_shape``: mean over the items (:class:`ObjectCrop`) of the BCE of each crop's logits against its
        complete mask."""
        terms = [nn.functional.binary_cross_entropy_with_logits(self(item.crop[None])[0, 0], item.target)
                 for item in items]
        return {"loss_shape": torch.stack(terms).mean()}

    def forward(self, crop):
        if crop.ndim != 5 or crop.shape[1] != GEOMETRY_CHANNELS + 1 or any(d % self.STRIDE for d in crop.shape[2:]):
            raise ValueError(f"crop must be (B, {GEOMETRY_CHANNELS + 1}, x, y, z) with x, y, z multiples of "
                             f"{self.STRIDE}, got {tuple(crop.shape)}")
        d1 = self.down1(crop)
        d2 = self.down2(d1)
        return self.out(self.up1(torch.cat([d1, self.up2(d2)], dim=1)))


@dataclass
class ObjectCrop:
    """One training item of :class:`ShapeCompletionNet`: ``crop`` (3, x, y, z) from :func:`object_crop` and
    ``target`` (x, y, z) float32, the object's complete mask over the crop (0 in the padding)."""

    crop: torch.Tensor
    target: torch.Tensor

    def to(self, device) -> "ObjectCrop":
        return ObjectCrop(self.crop.to(device), self.target.to(device))


def object_crop(geometry, observed_mask, box, margin: int, multiple: int = ShapeCompletionNet.STRIDE):
    """The input crop of one object: geometry (2, X, Y, Z) and its observed mask (X, Y, Z) over the box's
    window grown by ``margin``, zero-padded (geometry -1 and 0) at the high end to a multiple of ``multiple``.

    Returns:
        (crop (3, x, y, z) float32, window (lo, hi) of the valid part in the scan's voxels).
    """
    shape = tuple(geometry.shape[1:])
    lo, hi = box_window(box, shape, margin)
    window = tuple(slice(a, b) for a, b in zip(lo, hi))
    part = torch.cat([geometry[(slice(None),) + window], observed_mask[window][None].float()])
    size = tuple(b - a for a, b in zip(lo, hi))
    return pad_geometry(part, padded_shape(size, multiple)), (lo, hi)


def completed_sample(sample: DetectionSample, occupancy: torch.Tensor, threshold: float = 0.5) -> DetectionSample:
    """The sample as a scene completion sees it: voxels predicted occupied (``occupancy`` (X, Y, Z) above
    ``threshold``) become observed surface (TSDF 0, observed 1); the rest keeps the scan's geometry."""
    filled = occupancy > threshold
    geometry = sample.geometry.clone()
    geometry[0][filled] = 0.0
    geometry[1][filled] = 1.0
    return dataclasses.replace(sample, geometry=geometry)


class SceneThenInstances:
    """*SC + IS*: complete the scene, then segment instances on the completed geometry with 3D-SIS; each
    detection's complete mask is its 3D-SIS mask on the completed scan (which covers the predicted voxels
    where they look like surface). Its masks are not cut to the predicted occupancy: that would drop the
    observed surface wherever the scene network misses it (trained for 300 steps, it predicts 1-1.5 % of a
    test scan's voxels against 2-5 % in the target)."""

    def __init__(self, scene: SceneCompletionNet, sis, threshold: float = 0.5):
        self.scene, self.sis, self.threshold = scene.eval(), sis.eval(), float(threshold)

    def parameters(self):
        return self.sis.parameters()

    @torch.no_grad()
    def predict(self, sample: DetectionSample, with_masks: bool = True) -> Completions:
        occupancy = self.scene.occupancy(sample.geometry)
        det = self.sis.predict(completed_sample(sample, occupancy, self.threshold), with_masks=with_masks)
        return Completions(det.boxes, det.labels, det.scores, det.masks, occupancy)


class InstancesThenShapes:
    """*IS + SC*: 3D-SIS on the partial scan, then each detection's crop (geometry and its 3D-SIS mask)
    completed by the shape completion network, kept inside the detection's box."""

    def __init__(self, sis, shape_net: ShapeCompletionNet, threshold: float = 0.5):
        self.sis, self.shape_net, self.threshold = sis.eval(), shape_net.eval(), float(threshold)

    def parameters(self):
        return self.sis.parameters()

    @torch.no_grad()
    def predict(self, sample: DetectionSample, with_masks: bool = True) -> Completions:
        det = self.sis.predict(sample, with_masks=True)
        shape = tuple(sample.geometry.shape[1:])
        masks = torch.zeros((len(det.boxes),) + shape, dtype=torch.bool, device=det.boxes.device)
        for d, box in enumerate(det.boxes):
            crop, (lo, hi) = object_crop(sample.geometry, det.masks[d], box, self.shape_net.config.margin)
            logits = self.shape_net(crop[None])[0, 0]
            inner_lo, inner_hi = box_window(box, shape)
            inner = tuple(slice(a - o, b - o) for a, b, o in zip(inner_lo, inner_hi, lo))
            region = tuple(slice(a, b) for a, b in zip(inner_lo, inner_hi))
            masks[d][region] = torch.sigmoid(logits[inner]) > self.threshold
        return Completions(det.boxes, det.labels, det.scores, masks if with_masks else None)
