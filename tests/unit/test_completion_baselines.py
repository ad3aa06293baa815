"""RevealNet's decoupled baselines: the scene and shape completion networks, their crops and training, and the
SC + IS / IS + SC pipelines scored beside RevealNet and 3D-SIS."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from priors3d.data.datasets import detection_sample, load_split
from priors3d.data.prepare import make_chunk
from priors3d.models.completion import (InstancesThenShapes, SceneCompletionNet, SceneThenInstances,
                                        ShapeCompletionNet, completed_sample)
from priors3d.models.revealnet import RevealNetConfig
from priors3d.models.sis import Detections
from priors3d.nn.mask import box_window
from priors3d.train import completion as compl
from priors3d.train import revealnet as rn_train
from priors3d.train import sis as sis_train

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


@pytest.fixture(scope="module")
def scans():
    return load_split(SAMPLE, "train")


def test_scene_completion_learns_the_union_of_complete_objects(scans):
    torch.manual_seed(0)
    net = SceneCompletionNet(compl._scene_config(0.12))
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (20, 20, 28), max_frames=0), boxes="amodal",
                              complete_masks=True)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    history = []
    for _ in range(30):  # the 8-channel F5 of RevealNet's lean recipe: loss 0.80 -> 0.49 in 30 steps
        loss = net.losses([sample])["loss_scene"]
        history.append(loss.item())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert np.mean(history[-3:]) < 0.7 * np.mean(history[:3])
    odd = detection_sample(make_chunk(scans[0], (0, 0, 0), (21, 19, 27), max_frames=0))
    occupancy = net.occupancy(odd.geometry)
    assert occupancy.shape == (21, 19, 27) and 0 <= occupancy.min() and occupancy.max() <= 1
    with pytest.raises(ValueError, match="use_color=False"):
        SceneCompletionNet(RevealNetConfig(anchors_small=[[1, 1, 1]], anchors_large=[[2, 2, 2]]))


def test_completed_sample_turns_predicted_voxels_into_surface(scans):
    sample = detection_sample(scans[0], num_views=0)
    occupancy = torch.zeros(sample.geometry.shape[1:])
    occupancy[3:6, 4:8, 2:5] = 0.9
    done = completed_sample(sample, occupancy)
    filled = occupancy > 0.5
    assert torch.all(done.geometry[0][filled] == 0) and torch.all(done.geometry[1][filled] == 1)
    assert torch.equal(done.geometry[:, ~filled], sample.geometry[:, ~filled])


def test_object_crops_hold_the_complete_mask_of_their_object(scans):
    data = compl.ObjectCropDataset(scans[:1], margin=2, jitter=0.0)
    sample = data.samples[0]
    for g in range(len(sample.boxes)):
        item = data[g]
        lo, hi = box_window(sample.boxes[g], sample.geometry.shape[1:], 2)
        size = tuple(b - a for a, b in zip(lo, hi))
        assert all(d % ShapeCompletionNet.STRIDE == 0 and d >= s for d, s in zip(item.crop.shape[1:], size))
        window = tuple(slice(a, b) for a, b in zip(lo, hi))
        inner = tuple(slice(0, s) for s in size)
        assert torch.equal(item.target[inner].bool(), sample.complete[g][window])
        assert item.target.sum() == item.target[inner].sum()  # nothing in the padding
        assert torch.equal(item.crop[2][inner].bool(), (sample.instance == g + 1)[window])
        assert torch.equal(item.crop[:2][(slice(None),) + inner], sample.geometry[(slice(None),) + window])
    jittered = compl.ObjectCropDataset(scans[:1], margin=2, jitter=0.2, seed=3)
    assert torch.equal(jittered[1].crop, jittered[1].crop)  # the same item twice: the same draw
    jittered.set_epoch(1)
    assert jittered[1].crop.shape != data[1].crop.shape or not torch.equal(jittered[1].crop, data[1].crop)


def test_shape_net_refuses_crops_off_its_stride():
    net = ShapeCompletionNet()
    assert net(torch.zeros(1, 3, 8, 4, 12)).shape == (1, 1, 8, 4, 12)
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.zeros(1, 3, 8, 6, 12))


class FixedDetector:
    """A stand-in 3D-SIS: the sample's amodal boxes with their observed masks."""

    def __init__(self):
        self.seen = None

    def eval(self):
        return self

    def parameters(self):
        return iter([])

    def predict(self, sample, with_masks=True):
        self.seen = sample
        masks = torch.stack([sample.instance == g + 1 for g in range(len(sample.boxes))])
        return Detections(sample.boxes, sample.labels, torch.ones(len(sample.boxes)), masks)


def test_pipelines_keep_their_masks_inside_the_detections(scans):
    sample = detection_sample(scans[0], num_views=0, boxes="amodal", complete_masks=True)
    torch.manual_seed(0)
    scene = SceneCompletionNet(compl._scene_config(0.12))
    detector = FixedDetector()
    out = SceneThenInstances(scene, detector).predict(sample)
    occupancy = scene.occupancy(sample.geometry) > 0.5
    assert torch.equal(detector.seen.geometry[1], (sample.geometry[1] > 0) | occupancy)  # 3D-SIS saw the completion
    assert torch.equal(out.masks, detector.predict(detector.seen).masks)  # its masks on the completed scan
    out = InstancesThenShapes(detector, ShapeCompletionNet()).predict(sample)
    for box, mask in zip(out.boxes, out.masks):
        lo, hi = box_window(box, mask.shape)
        outside = mask.clone()
        outside[tuple(slice(a, b) for a, b in zip(lo, hi))] = False
        assert not outside.any()


def test_train_and_score_the_baselines_beside_revealnet_and_3d_sis(tmp_path):
    for network in compl.NETWORKS:
        s = compl.train_completion(SAMPLE, tmp_path, network=network, recipe="quick", progress=False)
        assert s["steps"] == 4 and Path(s["checkpoint"]).exists()
        with pytest.raises(FileExistsError, match="--resume"):
            compl.train_completion(SAMPLE, tmp_path, network=network, recipe="quick", progress=False)
    sis_train.train_sis(SAMPLE, tmp_path, variant="geo", progress=False,
                        recipe=sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1))
    rn_train.train_revealnet(SAMPLE, tmp_path, variant="no-color", progress=False, limit_scans=1,
                             recipe=rn_train.RevealNetRecipe(steps=(1,), batch_size=1, lr_decay_steps=0))
    results = rn_train.evaluate_revealnet_variants(SAMPLE, tmp_path, tmp_path / "eval", ("no-color",), split="val",
                                                   progress=False, sis_variant="geo", limit_scans=1)
    assert list(results) == ["3D-SIS", "SC + IS", "IS + SC", "no-color"]
    tables = (tmp_path / "eval" / "revealnet_tables.md").read_text()
    assert "| SC + IS |" in tables and "| IS + SC |" in tables and "Figure 4.5" in tables
    # a second seed of 3D-SIS gives its baselines a second run too (their completion networks train once)
    sis_train.train_sis(SAMPLE, tmp_path, variant="geo", seed=1, progress=False,
                        recipe=sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1))
    rn_train.train_revealnet(SAMPLE, tmp_path, variant="no-color", seed=1, progress=False, limit_scans=1,
                             recipe=rn_train.RevealNetRecipe(steps=(1,), batch_size=1, lr_decay_steps=0))
    results = rn_train.evaluate_revealnet_variants(SAMPLE, tmp_path, tmp_path / "eval", ("no-color",), split="val",
                                                   progress=False, sis_variant="geo", seeds=(0, 1), limit_scans=1)
    assert list(results) == ["3D-SIS", "SC + IS", "IS + SC", "3D-SIS seed 1", "SC + IS seed 1", "IS + SC seed 1",
                             "no-color", "no-color seed 1"]
    metrics = json.loads((tmp_path / "eval" / "revealnet_metrics.json").read_text())
    assert metrics["3D-SIS seed 1"]["variant"] == "geo" and metrics["seeds"]["IS + SC"]["runs"] == 2
    with pytest.raises(ValueError, match="network='volume'"):
        compl.checkpoint_path(tmp_path, "volume")
