"""3D-SIS: training samples, mask crops and targets, the model's stages, staged training with resume."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from priors3d.data.datasets import (ChunkDataset, detection_sample, geometry_input, load_split, observed_boxes,
                                    split_paths)
from priors3d.data.prepare import make_chunk
from priors3d.eval.detection import MASK_THRESHOLDS, choose_mask_threshold, predicted_instances, scan_instances
from priors3d.geometry.boxes import boxes_voxels_to_metres
from priors3d.models.sis import SIS3D, STAGES, Detections, SISConfig, anchors_from_boxes, thin_anchor_split
from priors3d.nn.blocks import BatchNorm3d, stack_channels_last
from priors3d.nn.detector import DetectorConfig
from priors3d.nn.mask import MaskBackbone, box_mask_logits, box_window, mask_targets, merge_windows
from priors3d.train import sis as sis_train
from priors3d.train.checkpoint import load_checkpoint

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


@pytest.fixture(scope="module")
def scans():
    return load_split(SAMPLE, "train")


def geo_model(scans, seed=0, **overrides):
    small, large = anchors_from_boxes(sis_train.training_box_sizes(scans), scans[0].grid.voxel_size, k=6)
    torch.manual_seed(seed)
    cfg = SISConfig(anchors_small=small, anchors_large=large, use_color=False, **overrides)
    return SIS3D(cfg)


# --- samples --------------------------------------------------------------------------------------------
def test_split_paths_errors(tmp_path):
    with pytest.raises(ValueError, match="dataset.json"):
        split_paths(tmp_path, "train")
    with pytest.raises(ValueError, match="split='dev'"):
        split_paths(SAMPLE, "dev")


def test_geometry_input_channels(scans):
    scan = scans[0]
    g = geometry_input(scan).numpy()
    observed = scan.weight > 0
    assert g.shape == (2,) + tuple(scan.grid.shape)
    assert np.array_equal(g[1] > 0, observed)
    assert np.all(g[0][~observed] == -1.0)
    assert g[0].min() >= -1 and g[0].max() <= 1
    trunc = scan.meta["config"]["trunc_voxels"]
    np.testing.assert_allclose(g[0][observed], np.clip(scan.tsdf[observed] / trunc, -1, 1), atol=1e-6)


def test_detection_sample_boxes_and_instances(scans):
    scan = scans[0]
    s = detection_sample(scan, num_views=3, boxes="amodal")
    assert s.num_views == 3 and s.color.shape[0] == 3
    np.testing.assert_allclose(boxes_voxels_to_metres(s.boxes.double(), scan.grid), scan.boxes, atol=1e-4)
    margin = scan.meta["config"]["label_distance_voxels"]  # surface labels reach this far from the mesh
    for g in range(len(s.boxes)):  # every object's observed voxel centres lie near its amodal box
        centres = torch.nonzero(s.instance == g + 1).float() + 0.5
        assert len(centres)
        assert torch.all(centres >= s.boxes[g, :3] - margin - 1e-4)
        assert torch.all(centres <= s.boxes[g, 3:] + margin + 1e-4)
    assert s.with_views(1).num_views == 1
    with pytest.raises(ValueError, match="boxes='visible'"):
        detection_sample(scan, boxes="visible")


def test_observed_boxes_are_the_tight_boxes_of_the_labelled_voxels():
    instance = np.zeros((6, 5, 4), np.int64)
    instance[1, 2, 3] = 1                      # one voxel: [1, 2) x [2, 3) x [3, 4)
    instance[0:3, 1, 0] = instance[4, 4, 2] = 3  # id 2 has no voxel
    boxes = observed_boxes(instance, 3)
    np.testing.assert_array_equal(boxes[0], [1, 2, 3, 2, 3, 4])
    assert np.isnan(boxes[1]).all()
    np.testing.assert_array_equal(boxes[2], [0, 1, 0, 5, 5, 3])


def test_observed_sample_drops_unseen_objects_and_renumbers(scans):
    chunk = make_chunk(scans[0], (0, 0, 0), (14, 14, 28), max_frames=0)
    amodal, seen = detection_sample(chunk, boxes="amodal"), detection_sample(chunk)
    present = [g for g in range(len(amodal.boxes)) if (amodal.instance == g + 1).any()]
    assert len(seen.boxes) == len(present) and seen.labels.tolist() == amodal.labels[present].tolist()
    for new, old in enumerate(present):
        voxels = torch.nonzero(seen.instance == new + 1)
        assert torch.equal(voxels, torch.nonzero(amodal.instance == old + 1))
        torch.testing.assert_close(seen.boxes[new], torch.cat([voxels.min(0).values, voxels.max(0).values + 1]).float())
    assert int(seen.instance.max()) == len(present)


def test_chunk_dataset_is_reproducible(scans):
    a = ChunkDataset(scans, size_m=(1.0, 1.0, None), num_views=2, seed=3)
    b = ChunkDataset(scans, size_m=(1.0, 1.0, None), num_views=2, seed=3)
    x, y = a[1], b[1]
    assert torch.equal(x.geometry, y.geometry) and torch.equal(x.boxes, y.boxes)
    a.set_epoch(1)
    assert any(a[i].name != b[i].name or not torch.equal(a[i].geometry, b[i].geometry) for i in range(len(a)))
    assert x.geometry.shape[1] <= round(1.0 / scans[0].grid.voxel_size) and x.num_views <= 2
    with pytest.raises(IndexError):
        a[len(a)]


# --- masks ----------------------------------------------------------------------------------------------
def test_mask_crops_equal_whole_volume_pass():
    torch.manual_seed(0)
    net = MaskBackbone(2, 3, num_classes=4, branch_width=4, width=6)
    geometry, color = torch.randn(2, 20, 18, 16), torch.randn(3, 20, 18, 16)
    full = net(geometry[None], color[None])[0]
    boxes = torch.tensor([[2.3, 3.0, 1.5, 9.1, 8.0, 7.2], [0.0, 0.0, 0.0, 4.0, 5.0, 3.0], [12.5, 10.0, 9.0, 20.0, 18.0, 16.0]])
    classes = torch.tensor([1, 3, 0])
    assert net.radius == 4
    # one small box: a padded crop; three times the three boxes: their windows outgrow the volume, one pass
    for boxes, classes in ((boxes[1:2], classes[1:2]), (boxes, classes), (boxes.repeat(3, 1), classes.repeat(3))):
        for (lo, crop), box, c in zip(box_mask_logits(net, geometry, color, boxes, classes), boxes, classes):
            wlo, whi = box_window(box, geometry.shape[1:])
            assert tuple(lo) == wlo
            expected = full[c][tuple(slice(a, b) for a, b in zip(wlo, whi))]
            torch.testing.assert_close(crop, expected, atol=1e-5, rtol=1e-5)


def test_mask_logits_run_the_backbone_once_per_merged_window():
    torch.manual_seed(0)
    net = MaskBackbone(2, 0, num_classes=3, branch_width=4, width=6)
    geometry = torch.randn(2, 20, 18, 16)
    full = net(geometry[None])[0]
    calls = []
    net.register_forward_hook(lambda module, args, output: calls.append(tuple(output.shape[2:])))
    overlapping = torch.tensor([[0.0, 0.0, 0.0, 4.0, 5.0, 3.0], [1.0, 0.0, 0.0, 5.0, 5.0, 3.0]])
    apart = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0], [14.0, 12.0, 10.0, 16.0, 14.0, 12.0]])
    empty = torch.tensor([[3.0, 3.0, 3.0, 3.0, 6.0, 6.0]])
    for boxes, passes in ((overlapping, [(9, 9, 7)]), (apart, [(6, 6, 6), (10, 10, 10)]), (empty, [])):
        calls.clear()
        classes = torch.arange(len(boxes)) % 3
        result = box_mask_logits(net, geometry, None, boxes, classes)
        assert calls == passes
        for (lo, crop), box, c in zip(result, boxes, classes):
            wlo, whi = box_window(box, geometry.shape[1:])
            assert tuple(lo) == wlo
            expected = full[c][tuple(slice(a, b) for a, b in zip(wlo, whi))]
            if expected.numel() == 0:
                assert crop.numel() == 0
            else:
                torch.testing.assert_close(crop, expected, atol=1e-5, rtol=1e-5)


def test_merge_windows_joins_only_where_one_window_is_no_larger():
    a, b = ((0, 0, 0), (4, 4, 4)), ((2, 0, 0), (6, 4, 4))  # union 96 voxels <= 64 + 64
    c = ((10, 10, 10), (12, 12, 12))  # with a and b: 12^3 voxels, far more than apart
    d = ((5, 0, 0), (11, 4, 4))  # touches the merged a+b only after it has grown
    assert merge_windows([a, b, c]) == [((0, 0, 0), (6, 4, 4), [0, 1]), (c[0], c[1], [2])]
    assert merge_windows([a, d, b]) == [((0, 0, 0), (11, 4, 4), [0, 1, 2])]
    assert merge_windows([]) == []


def test_box_window_rounds_outwards_and_clips():
    assert box_window([2.3, 3.0, -1.0, 9.1, 8.0, 40.0], (20, 20, 20)) == ((2, 3, 0), (10, 8, 20))
    assert box_window([2.3, 3.0, 4.0, 9.1, 8.0, 5.0], (20, 20, 20), pad=3) == ((0, 0, 1), (13, 11, 8))


def test_mask_targets_cut_to_both_boxes():
    instance = torch.zeros(10, 10, 10, dtype=torch.long)
    instance[2:6, 2:6, 2:6] = 1  # object 0
    instance[6:8, 2:4, 2:4] = 2  # object 1, another instance
    gt = torch.tensor([[2.0, 2, 2, 6, 6, 6], [6.0, 2, 2, 8, 4, 4]])
    box = torch.tensor([[4.0, 2, 2, 8, 6, 6]])  # overlaps object 0's box on x in [4, 6)
    (t,) = mask_targets(box, gt, torch.tensor([0]), instance)
    assert t.shape == (4, 4, 4)
    expected = torch.zeros(4, 4, 4)
    expected[0:2] = 1.0  # x = 4, 5 of object 0; x = 6, 7 hold object 1, not a target
    assert torch.equal(t, expected)


# --- the model ------------------------------------------------------------------------------------------
def test_stages_add_losses(scans):
    model = geo_model(scans)
    sample = detection_sample(scans[0], num_views=0)
    keys = []
    for stage in STAGES:
        losses = model.losses(sample, stage, generator=torch.Generator().manual_seed(0))
        assert all(torch.isfinite(v) for v in losses.values())
        keys.append(set(losses))
    assert keys[0] == {"loss_rpn_cls", "loss_rpn_box"}
    assert keys[0] < keys[1] < keys[2] and "loss_mask" in keys[2]
    with pytest.raises(ValueError, match="stage"):
        model.losses(sample, "everything")


def test_model_fits_one_chunk_and_predicts(scans):
    model = geo_model(scans)
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (20, 20, 28), max_frames=0))
    assert len(sample.boxes) >= 2
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rpn = []
    for step in range(33):
        stage = "rpn" if step < 30 else "mask"
        losses = model.losses(sample, stage, generator=torch.Generator().manual_seed(step))
        rpn.append((losses["loss_rpn_cls"] + losses["loss_rpn_box"]).item())
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    assert np.mean(rpn[-6:]) < 0.7 * np.mean(rpn[:3])
    det = model.predict(sample)
    assert det.masks.shape == (len(det.boxes),) + tuple(sample.geometry.shape[1:])
    assert torch.all(det.scores[:-1] >= det.scores[1:])
    for box, mask in zip(det.boxes, det.masks):  # masks stay inside their boxes' windows
        lo, hi = box_window(box, mask.shape)
        outside = mask.clone()
        outside[tuple(slice(a, b) for a, b in zip(lo, hi))] = False
        assert not outside.any()


def test_roi_align_and_jittered_rois_reach_the_roi_head_and_its_gradient_the_backbone(scans):
    # 3D-SIS's defaults turn the three detection options on; the shared detector's (RevealNet's) keep them off
    assert (SISConfig.roi_align, SISConfig.cls_gt_jitter, SISConfig.rpn_pre_nms_peaks) == (True, 4, True)
    assert (DetectorConfig.roi_align, DetectorConfig.cls_gt_jitter, DetectorConfig.rpn_pre_nms_peaks) == (False, 0, False)
    off = geo_model(scans, roi_align=False, cls_gt_jitter=0, rpn_pre_nms_peaks=False)
    assert not off.roi_head.pooler.align and off.roi_head.sampling["gt_jitter"] == 0 and not off.rpn.pre_nms_peaks
    model = geo_model(scans)
    assert model.roi_head.pooler.align and model.roi_head.sampling["gt_jitter"] == 4 and model.rpn.pre_nms_peaks
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (20, 20, 28), max_frames=0))
    losses = model.losses(sample, "classifier", generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in losses.values())
    (losses["loss_cls"] + losses["loss_box"]).backward()  # the classifier's losses alone
    last = model.backbone.level2[0]
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in last.parameters())


def test_thin_anchor_split_by_the_shortest_side():
    small = [[5.0, 5.0, 6.0], [3.2, 8.5, 6.6], [9.2, 3.1, 6.8], [6.0, 11.0, 10.0]]
    others, thin = thin_anchor_split(small, 0.08, 0.3)  # 3.2 and 3.1 voxels are 0.256 and 0.248 m
    assert thin == [small[1], small[2]] and others == [small[0], small[3]]
    for side in (0.1, 0.5):  # none thin, all thin
        with pytest.raises(ValueError, match="thin_anchor_side"):
            thin_anchor_split(small, 0.08, side)


def test_the_thin_anchors_are_a_third_level_at_full_resolution(scans):
    plain = geo_model(scans)
    side = float(min(min(a) for a in plain.config.anchors_small)) * plain.config.voxel_size
    model = geo_model(scans, thin_anchor_side=side)
    rpn = model.rpn.anchor_generator
    assert rpn.strides == (2, 2, 1) and plain.rpn.anchor_generator.strides == (2, 2)
    assert rpn.num_anchors(0) + rpn.num_anchors(2) == plain.rpn.anchor_generator.num_anchors(0) and rpn.num_anchors(2) >= 1
    assert model.roi_head.pooler.level_to_map == [1, 1, 1] and plain.backbone.fine is None
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (21, 20, 27), max_frames=0))
    geometry, _ = model.input_volumes([sample])
    level1, level2, fine = model.backbone(geometry)
    assert fine.shape == (1, model.config.fine_width, 21, 20, 27) and level2.shape[2:] == (10, 10, 13)
    losses = model.losses(sample, "classifier", generator=torch.Generator().manual_seed(0))
    (losses["loss_rpn_cls"] + losses["loss_rpn_box"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.backbone.fine_geometry.parameters())
    det = model.predict(sample)
    assert det.masks.shape[1:] == (21, 20, 27)


def test_the_channels_last_layout_changes_no_loss_and_no_gradient(scans):
    model = geo_model(scans)
    twin = geo_model(scans)
    twin.channels_last_geometry = twin.channels_last_color = False
    assert SIS3D.channels_last_geometry and torch.equal(next(model.parameters()), next(twin.parameters()))
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (20, 20, 28), max_frames=0))
    results = []
    for m in (model, twin):
        losses = m.losses([sample, sample], "mask", generator=torch.Generator().manual_seed(0))
        grads = torch.autograd.grad(sum(losses.values()), [p for p in m.parameters()])
        results.append(({k: v.item() for k, v in losses.items()}, grads))
    (losses, grads), (twin_losses, twin_grads) = results
    assert losses.keys() == twin_losses.keys()
    for key in losses:
        assert losses[key] == pytest.approx(twin_losses[key], rel=1e-4, abs=1e-6), key
    # float32 sums in another order: the whole gradient agrees to float rounding (1.5e-3 apart with torch's
    # own channels-last BatchNorm kernel, whose one-pass variance loses digits)
    got, want = (torch.cat([g.flatten() for g in gs]) for gs in (grads, twin_grads))
    assert ((got - want).norm() / want.norm()).item() < 1e-5


def test_channels_last_batch_norm_keeps_the_values_gradients_and_running_statistics():
    torch.manual_seed(0)
    norm, reference = BatchNorm3d(5).double(), nn.BatchNorm3d(5).double()
    x = torch.randn(2, 5, 4, 6, 3, dtype=torch.float64) * 0.05 + 20  # a large mean against the spread
    last = stack_channels_last(list(x)).requires_grad_()
    for _ in range(2):  # the running statistics after two steps
        out, expected = norm(last), reference(last)
    assert out.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(out, expected)
    g = torch.randn_like(out)
    for a, b in zip(torch.autograd.grad(out, (last, norm.weight, norm.bias), g),
                    torch.autograd.grad(expected, (last, reference.weight, reference.bias), g)):
        torch.testing.assert_close(a, b)
    for key, value in reference.state_dict().items():
        torch.testing.assert_close(norm.state_dict()[key], value)
    norm.eval()
    torch.testing.assert_close(norm(last), reference.eval()(last))


def test_batched_losses_need_one_shape(scans):
    model = geo_model(scans)
    a, b = detection_sample(scans[0], 0), detection_sample(scans[1], 0)
    with pytest.raises(ValueError, match="one volume shape"):
        model.losses([a, b], "rpn")
    shape = np.maximum(a.geometry.shape[1:], b.geometry.shape[1:])
    losses = model.losses([a.padded(shape), b.padded(shape)], "mask", generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in losses.values())


def test_padding_adds_unobserved_voxels(scans):
    s = detection_sample(scans[0], 2)
    X, Y, Z = s.geometry.shape[1:]
    p = s.padded((X + 3, Y, Z + 1))
    assert p.grid.shape == (X + 3, Y, Z + 1) and p.grid.origin == s.grid.origin
    assert torch.equal(p.geometry[:, :X, :, :Z], s.geometry)
    assert torch.all(p.geometry[0, X:] == -1) and torch.all(p.geometry[1, X:] == 0)
    assert torch.all(p.instance[X:] == 0) and torch.equal(p.boxes, s.boxes)
    with pytest.raises(ValueError, match="no smaller"):
        s.padded((X - 1, Y, Z))


def test_color_model_requires_encoder(scans):
    cfg = SISConfig(anchors_small=[[2, 2, 2]], anchors_large=[[8, 8, 8]], use_color=True, color_channels=8)
    with pytest.raises(ValueError, match="color_encoder"):
        SIS3D(cfg)
    with pytest.raises(ValueError, match="anchors"):
        SIS3D(SISConfig(use_color=False))


def test_config_round_trip_and_unknown_keys():
    cfg = SISConfig(anchors_small=[[1.0, 2.0, 3.0]], anchors_large=[[4.0, 5.0, 6.0]])
    assert SISConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        SISConfig.from_dict({**cfg.to_dict(), "layers": 3})


# --- training -------------------------------------------------------------------------------------------
def params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_train_resume_after_interruption_equals_straight_run(tmp_path, monkeypatch):
    recipe = sis_train.SISRecipe(steps=(2, 2, 2), batch_size=1, checkpoint_every=1)
    straight = sis_train.train_sis(SAMPLE, tmp_path / "a", variant="geo", recipe=recipe, progress=False)
    assert straight["steps"] == 6 and Path(straight["checkpoint"]).exists()

    calls = {"n": 0}
    original = SIS3D.losses

    def interrupted(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(SIS3D, "losses", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sis_train.train_sis(SAMPLE, tmp_path / "b", variant="geo", recipe=recipe, progress=False)
    monkeypatch.setattr(SIS3D, "losses", original)
    resumed = sis_train.train_sis(SAMPLE, tmp_path / "b", variant="geo", recipe=recipe, progress=False, resume=True)
    assert resumed["resumed_from"] == 3
    a = sis_train.load_sis(straight["checkpoint"])
    b = sis_train.load_sis(resumed["checkpoint"])
    assert torch.equal(params(a), params(b))
    # the mask threshold chosen on the val scan after training travels with the checkpoint
    assert straight["mask_threshold"] in MASK_THRESHOLDS and set(straight["mask_threshold_val_map50"]) == {"0.5", "0.4", "0.3"}
    assert load_checkpoint(straight["checkpoint"])["extra"]["mask_threshold"] == straight["mask_threshold"]
    assert a.config.mask_threshold == straight["mask_threshold"] and b.config.mask_threshold == resumed["mask_threshold"]


def test_the_mask_threshold_is_the_one_with_the_best_validation_masks():
    from types import SimpleNamespace

    class ConfidentBelow:  # perfect masks, at probability 0.35 (an under-confident mask head)
        config = SimpleNamespace(mask_threshold=0.5)

        def predict(self, sample, with_masks=True):
            ids = torch.arange(1, len(sample.boxes) + 1)
            windows = [((0, 0, 0), 0.35 * (sample.instance == i).float()) for i in ids]
            det = Detections(sample.boxes, sample.labels, torch.ones(len(ids)),
                             torch.zeros((len(ids),) + sample.instance.shape, dtype=torch.bool), windows)
            return det.thresholded(self.config.mask_threshold)

    model, scans = ConfidentBelow(), load_split(SAMPLE, "val")
    threshold, scores = choose_mask_threshold(model, scans)
    assert threshold == 0.3 and model.config.mask_threshold == 0.3
    assert scores == {"0.5": 0.0, "0.4": 0.0, "0.3": 100.0}
    assert choose_mask_threshold(model, scans, thresholds=(0.2, 0.3))[0] == 0.2  # a tie keeps the first
    with pytest.raises(ValueError, match="scans is empty"):
        choose_mask_threshold(model, [])
    with pytest.raises(ValueError, match="thresholds"):
        choose_mask_threshold(model, scans, thresholds=(0.5, 1.0))


def test_one_pass_threshold_choice_scores_as_a_pass_per_threshold(scans):
    from priors3d.eval.detection import evaluate_detector

    model = geo_model(scans, rpn_post_nms_test=40).eval()
    val = load_split(SAMPLE, "val")
    for m in model.modules():  # random batch statistics that keep the untrained mask head's output varied
        if isinstance(m, BatchNorm3d):
            m.running_var.fill_(4.0)
    det = model.predict(detection_sample(val[0]))
    assert len(det.boxes) > 0 and len(det.mask_windows) == len(det.boxes)
    assert torch.equal(det.thresholded(model.config.mask_threshold).masks, det.masks)
    assert not torch.equal(det.thresholded(0.3).masks, det.thresholded(0.7).masks)
    _, scores = choose_mask_threshold(model, val, thresholds=(0.3, 0.5, 0.7))
    for threshold in (0.3, 0.5, 0.7):
        model.config.mask_threshold = threshold
        mask = evaluate_detector(model, val, progress=False)["mask"]
        assert scores[str(threshold)] == round(100.0 * float(mask.mean[list(mask.thresholds).index(0.5)]), 2)
    with pytest.raises(ValueError, match="mask_windows is None"):
        model.predict(detection_sample(val[0]), with_masks=False).thresholded(0.5)


def test_recipe_divides_the_learning_rate_by_ten_for_its_last_steps(tmp_path):
    recipe = sis_train.SISRecipe(steps=(3, 2, 2), lr=1e-3, lr_decay_steps=2)
    assert [recipe.schedule()(s) for s in range(7)] == [1e-3] * 5 + [1e-4] * 2
    assert sis_train.SISRecipe(steps=(1, 1, 1), lr_decay_steps=0).schedule()(2) == sis_train.SISRecipe().lr
    with pytest.raises(ValueError, match="lr_decay_steps=-1"):
        sis_train.SISRecipe(lr_decay_steps=-1)
    with pytest.raises(ValueError, match=r"steps=\[1, 1\] gives 2 stage lengths; this model trains in 3"):
        sis_train.SISRecipe(steps=(1, 1))
    for decayed, expected in ((0, 1e-3), (1, 1e-4)):  # the optimiser of the last step ran at that rate
        run = sis_train.train_sis(SAMPLE, tmp_path / str(decayed), variant="geo", progress=False,
                                  recipe=sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1, lr_decay_steps=decayed))
        state = load_checkpoint(run["checkpoint"])
        assert [g["lr"] for g in state["optimizer"]["param_groups"]] == pytest.approx([expected])


def test_resume_rejects_other_configuration(tmp_path):
    recipe = sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1, checkpoint_every=1)
    sis_train.train_sis(SAMPLE, tmp_path, variant="geo", recipe=recipe, progress=False)
    other = sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1, lr=0.5, checkpoint_every=1)
    with pytest.raises(ValueError, match="lr"):
        sis_train.train_sis(SAMPLE, tmp_path, variant="geo", recipe=other, progress=False, resume=True)


def test_evaluate_sis_on_ground_truth_like_predictions(scans):
    """Predictions equal to the ground truth give AP 1 through the whole evaluation path."""
    sample = detection_sample(scans[0])
    gt, void = scan_instances(sample)
    det = Detections(boxes=sample.boxes, labels=sample.labels, scores=torch.ones(len(sample.boxes)),
                     masks=torch.stack([sample.instance == g + 1 for g in range(len(sample.boxes))]))
    pred = predicted_instances(sample, det)
    from priors3d.eval.instances import evaluate_instances

    ids = sorted(set(gt.classes.tolist()))
    for kind, kw in (("box", {}), ("mask", {"void": [void]})):
        table = evaluate_instances([pred], [gt], ids, kind=kind, **kw)
        assert np.allclose(table.mean, 1.0)


def test_cli_variant_lists(tmp_path, capsys):
    from priors3d.cli import main

    base = ["--data-dir", str(SAMPLE), "--no-progress"]
    assert main(["train", "sis", *base, "--out", str(tmp_path), "--variant", "geo,lamp", "--steps", "1,1,1"]) == 2
    assert "--variant='geo,lamp': unknown ['lamp']" in capsys.readouterr().err
    assert not (tmp_path / "sis_geo.pt").exists()  # checked before any training starts
    assert main(["train", "enet", *base, "--out", str(tmp_path), "--steps", "1", "--batch-size", "2"]) == 0
    assert main(["train", "sis", *base, "--out", str(tmp_path), "--variant", "geo,geo+1view", "--steps", "1,1,1"]) == 0
    assert (tmp_path / "sis_geo.pt").exists() and (tmp_path / "sis_geo+1view.pt").exists()
    assert main(["eval", "sis", *base, "--models", str(tmp_path), "--out", str(tmp_path / "eval"), "--split", "val",
                 "--variant", "geo+1view,geo"]) == 0
    tables = (tmp_path / "eval" / "sis_tables.md").read_text()
    assert "| geo+1view |" in tables and "| geo |" in tables and "| geo+3views |" not in tables
    assert main(["eval", "sis", *base, "--models", str(tmp_path), "--out", str(tmp_path / "eval"), "--split", "val",
                 "--variant", "geo,geo+9views"]) == 2
    assert "geo+9views" in capsys.readouterr().err


def test_cli_train_sis_steps_option(tmp_path, capsys):
    from priors3d.cli import main

    assert main(["train", "sis", "--data-dir", str(SAMPLE), "--out", str(tmp_path), "--variant", "geo",
                 "--steps", "2,1"]) == 2
    assert "--steps='2,1'" in capsys.readouterr().err
    assert main(["train", "sis", "--data-dir", str(SAMPLE), "--out", str(tmp_path), "--variant", "geo",
                 "--steps", "1,1,1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "sis_geo_train.json").read_text())
    log = summary["log"]
    assert [r["stage"] for r in log] == list(STAGES)
    assert all(r["seconds"] > 0 for r in log)
    assert summary["stage_seconds"] == {r["stage"]: round(r["seconds"], 1) for r in log}
    assert "rpn " in printed and "mask " in printed


def test_evaluate_variants_writes_tables_and_benchmark_files_that_agree(tmp_path):
    from priors3d.eval.benchmark_files import evaluate_folders

    recipe = sis_train.SISRecipe(steps=(2, 2, 2), batch_size=1, checkpoint_every=6)
    for seed in (0, 1):  # a repeat sits beside the first run
        s = sis_train.train_sis(SAMPLE, tmp_path / "models", variant="geo", recipe=recipe, seed=seed, progress=False)
        assert Path(s["checkpoint"]).name == ("sis_geo.pt" if seed == 0 else "sis_geo_seed1.pt")
    assert (tmp_path / "models" / "sis_geo_seed1_train.json").exists()
    results = sis_train.evaluate_variants(SAMPLE, tmp_path / "models", tmp_path / "sis", ("geo",), split="val",
                                          progress=False, seeds=(0, 1))
    tables = (tmp_path / "sis" / "sis_tables.md").read_text()
    assert "| geo |" in tables and "| geo seed 1 |" in tables and "Forward pass by scan size" in tables
    metrics = json.loads((tmp_path / "sis" / "sis_metrics.json").read_text())
    assert set(metrics) == {"geo", "geo seed 1", "seeds"}
    box50 = [float(results[r]["box"].mean[list(results[r]["box"].thresholds).index(0.5)]) for r in ("geo", "geo seed 1")]
    summary = metrics["seeds"]["geo"]
    assert summary["runs"] == 2 and summary["box"]["0.5"]["mean"] == pytest.approx(np.mean(box50))
    assert summary["box"]["0.5"]["spread"] == pytest.approx(max(box50) - min(box50))
    assert "| geo | 2 | " in tables  # the mean (spread) row
    with pytest.raises(ValueError, match="seeds"):
        sis_train.evaluate_variants(SAMPLE, tmp_path / "models", tmp_path / "sis", ("geo",), seeds=(0, 0))
    mask = results["geo"]["mask"]
    from_files = evaluate_folders(tmp_path / "sis" / "benchmark" / "pred", tmp_path / "sis" / "benchmark" / "gt",
                                  list(mask.class_ids))
    np.testing.assert_array_equal(from_files.num_gt, mask.num_gt)
    np.testing.assert_array_equal(from_files.num_pred, mask.num_pred)
    np.testing.assert_allclose(from_files.ap, mask.ap, equal_nan=True)


def test_detection_samples_carry_per_instance_complete_masks(scans):
    scan = scans[0]
    for kind in ("observed", "amodal"):
        plain = detection_sample(scan, boxes=kind)
        assert plain.complete is None
        sample = detection_sample(scan, boxes=kind, complete_masks=True)
        assert sample.complete.shape == (len(sample.boxes), *scan.grid.shape) and sample.complete.dtype == torch.bool
    amodal = detection_sample(scan, boxes="amodal", complete_masks=True)
    for i in range(scan.num_instances):
        assert torch.equal(amodal.complete[i], torch.from_numpy(scan.complete_mask(i)))
    # the other helpers keep the masks: padded with empty voxels, moved, fewer views
    grown = amodal.padded(tuple(s + 2 for s in scan.grid.shape))
    assert grown.complete.shape[1:] == grown.geometry.shape[1:] and grown.complete.sum() == amodal.complete.sum()
    assert torch.equal(amodal.with_views(1).complete, amodal.complete)
    assert amodal.with_views(1).num_views == 1


def test_mask_targets_from_per_instance_masks_equal_the_id_volume(scans):
    sample = detection_sample(scans[0])
    masks = torch.stack([sample.instance == g + 1 for g in range(len(sample.boxes))])
    boxes = sample.boxes + torch.tensor([1.0, -1, 0, 1, 0, -1])
    matched = torch.arange(len(boxes))
    from_ids = mask_targets(boxes, sample.boxes, matched, sample.instance)
    from_masks = mask_targets(boxes, sample.boxes, matched, masks)
    assert all(torch.equal(a, b) for a, b in zip(from_ids, from_masks))
    with pytest.raises(ValueError, match="per-instance masks"):
        mask_targets(boxes, sample.boxes, matched, masks[:1])


def test_cli_train_sis_refuses_to_replace_a_trained_model(tmp_path, capsys):
    from priors3d.cli import main

    args = ["train", "sis", "--data-dir", str(SAMPLE), "--out", str(tmp_path), "--variant", "geo", "--steps",
            "1,1,1", "--no-progress"]
    assert main(args) == 0
    before = (tmp_path / "sis_geo.pt").read_bytes()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "sis_geo.pt") in err and "--resume" in err and "--force" in err
    assert (tmp_path / "sis_geo.pt").read_bytes() == before
    assert main(args + ["--resume"]) == 0 and main(args + ["--force"]) == 0
