"""2D colour features (Section 3.5.1): the ENet encoder, 2D labels for frames, mIoU, and the 2D trainer."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import priors3d.train.loop as training_loop
from priors3d.cli import main
from priors3d.data.prepare import LABEL_FILL_VOXELS, frame_semantic_labels
from priors3d.data.scan import load_scan
from priors3d.eval.semantic import confusion_matrix, mean_iou, pixel_accuracy, semantic_iou
from priors3d.nn.enet import COLOR_MEAN, COLOR_STD, Bottleneck, ENetEncoder, InitialBlock
from priors3d.synth.build import PRESETS, build_scan, sample_scan_room
from priors3d.synth.rooms import build_room
from priors3d.synth.scanner import scene_from_objects
from priors3d.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from priors3d.train.enet import class_weights, load_enet, train_enet

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "data_small" / "scans"


# --- the encoder ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("height,width", [(144, 192), (37, 53), (8, 8), (9, 17), (1, 1)])
def test_output_stride_8_for_any_size(height, width):
    torch.manual_seed(0)
    model = ENetEncoder().eval()
    feats, logits = model(torch.randn(2, 3, height, width))
    assert feats.shape == (2, 64, math.ceil(height / 8), math.ceil(width / 8)) == \
        (2, model.feature_channels, *ENetEncoder.feature_size(height, width))
    assert logits.shape == (2, 11, height, width)
    assert model.features(torch.zeros(1, 3, height, width)).shape[1:] == feats.shape[1:]


def test_logits_are_the_upsampled_classifier_of_the_features():
    torch.manual_seed(0)
    model = ENetEncoder().eval()
    x = torch.randn(1, 3, 20, 28)
    feats, logits = model(x)
    expected = F.interpolate(model.classifier(feats), size=(20, 28), mode="bilinear", align_corners=False)
    assert torch.allclose(logits, expected)
    pred = model.predict(x)
    assert pred.shape == (1, 20, 28) and pred.dtype == torch.int64
    assert pred.min() >= 1 and torch.equal(pred, logits[:, 1:].argmax(1) + 1)  # void is never predicted


def slow_max_pool_ceil(x):
    """2x2 stride-2 max-pool that rounds the output size up, the last window clipped at the border."""
    B, C, H, W = x.shape
    out = torch.empty(B, C, (H + 1) // 2, (W + 1) // 2)
    for i in range(out.shape[2]):
        for j in range(out.shape[3]):
            out[:, :, i, j] = x[:, :, 2 * i:2 * i + 2, 2 * j:2 * j + 2].amax((-2, -1))
    return out


def test_initial_block_concatenates_conv_and_pool():
    torch.manual_seed(0)
    block = InitialBlock(3, 16).eval()
    x = torch.randn(2, 3, 9, 7)
    with torch.no_grad():
        block.out[0].weight.fill_(1.0), block.out[0].bias.zero_()  # BatchNorm = identity in eval mode
        block.out[0].running_mean.zero_(), block.out[0].running_var.fill_(1.0 - 1e-3)
        block.out[1].weight.fill_(1.0)  # PReLU = identity
        y = block(x)
    assert y.shape == (2, 16, 5, 4)
    assert torch.allclose(y[:, 13:], slow_max_pool_ceil(x), atol=1e-6)
    conv = F.conv2d(F.pad(x, (0, 1, 0, 1), mode="replicate"), block.conv.weight, stride=2, padding=1)
    assert torch.allclose(y[:, :13], conv, atol=1e-5)


def test_downsampling_shortcut_is_a_zero_padded_max_pool():
    torch.manual_seed(0)
    block = Bottleneck(16, 32, "downsample").eval()
    with torch.no_grad():
        block.extension[-2].weight.zero_(), block.extension[-2].bias.zero_()  # the extension branch gives 0
        x = torch.randn(2, 16, 11, 6)
        y = block(x)
    pooled = slow_max_pool_ceil(x)
    expected = F.prelu(torch.cat([pooled, torch.zeros(2, 16, 6, 3)], 1), block.act.weight)
    assert torch.allclose(y, expected, atol=1e-6)


@pytest.mark.parametrize("kind", ["regular", "dilated4", "asymmetric5"])
def test_bottlenecks_keep_the_size_and_are_residual(kind):
    torch.manual_seed(0)
    block = Bottleneck(32, 32, kind).eval()
    x = torch.randn(1, 32, 7, 10)
    assert block(x).shape == x.shape
    with torch.no_grad():
        block.extension[-2].weight.zero_(), block.extension[-2].bias.zero_()
    assert torch.allclose(block(x), F.prelu(x, block.act.weight))
    convs = [m for m in block.extension if isinstance(m, torch.nn.Conv2d)]
    if kind == "asymmetric5":
        assert [c.kernel_size for c in convs[1:3]] == [(5, 1), (1, 5)]
    if kind == "dilated4":
        assert convs[1].dilation == (4, 4)


def test_normalize_and_input_checks():
    model = ENetEncoder()
    images = np.random.default_rng(0).integers(0, 256, (2, 5, 6, 3), dtype=np.uint8)
    x = model.normalize(images)
    assert x.shape == (2, 3, 5, 6) and x.dtype == torch.float32
    expected = (images[1, 3, 4, 2] / 255.0 - COLOR_MEAN[2]) / COLOR_STD[2]
    assert float(x[1, 2, 3, 4]) == pytest.approx(expected, rel=1e-5)
    as_float = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    assert torch.allclose(model.normalize(as_float), x)
    assert torch.equal(model.normalize(images[0]), x[:1])
    with pytest.raises(ValueError, match=r"uint8 images must be \(B, H, W, 3\)"):
        model.normalize(np.zeros((2, 3, 5, 6), np.uint8))
    with pytest.raises(ValueError, match="output of normalize"):
        model(torch.from_numpy(images))
    with pytest.raises(ValueError, match=r"widths=\(16, 8, 64\)"):
        ENetEncoder(widths=(16, 8, 64))
    with pytest.raises(ValueError, match="stage2 entry 'dilated'"):
        ENetEncoder(stage2=("dilated",))
    with pytest.raises(ValueError, match="keeps its width"):
        Bottleneck(16, 32, "regular")


def test_config_rebuilds_the_same_architecture():
    model = ENetEncoder(widths=(8, 16, 24), stage1_blocks=1, stage2=("regular", "asymmetric3"), dropout=(0, 0))
    again = ENetEncoder(**json.loads(json.dumps(model.config())))
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    assert shapes == {k: v.shape for k, v in again.state_dict().items()}
    assert again.feature_channels == 24 and again(torch.randn(1, 3, 16, 16))[0].shape == (1, 24, 2, 2)


# --- 2D labels for frames --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_scan():
    return load_scan(DATA / "train" / "train_0000.npz")


def slow_labels(scan, n, fill=LABEL_FILL_VOXELS):
    """Pixel by pixel: the voxel's label, else the set of labels of the nearest labelled 3x3x3 neighbours."""
    K, T, sem = scan.intrinsics, scan.poses[n], scan.semantic
    origin, size, shape = np.asarray(scan.grid.origin), scan.grid.voxel_size, np.asarray(scan.grid.shape)
    H, W = scan.depth.shape[1:]
    allowed = {}
    for v in range(H):
        for u in range(W):
            z = float(scan.depth[n, v, u])
            if not z > 0:
                allowed[v, u] = {0}
                continue
            cam = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
            world = T[:3, :3] @ cam + T[:3, 3]
            idx = np.floor((world - origin) / size).astype(int)
            if (idx < 0).any() or (idx >= shape).any():
                allowed[v, u] = {0}
                continue
            if sem[tuple(idx)] > 0:
                allowed[v, u] = {int(sem[tuple(idx)])}
                continue
            best, labels = np.inf, {0}
            for d in np.ndindex(3, 3, 3):
                nb = idx + np.array(d) - 1
                if (nb < 0).any() or (nb >= shape).any() or sem[tuple(nb)] == 0:
                    continue
                dist = float(np.linalg.norm(nb - idx))
                if dist > fill + 1e-9:
                    continue
                if dist < best - 1e-9:
                    best, labels = dist, {int(sem[tuple(nb)])}
                elif abs(dist - best) <= 1e-9:
                    labels.add(int(sem[tuple(nb)]))
            allowed[v, u] = labels
    return allowed


def test_frame_labels_match_a_slow_reference(small_scan):
    labels = frame_semantic_labels(small_scan, frames=[5, 2])
    assert labels.shape == (2, *small_scan.depth.shape[1:]) and labels.dtype == np.uint8
    assert np.array_equal(labels[1], frame_semantic_labels(small_scan)[2])
    allowed = slow_labels(small_scan, 5)
    assert all(int(labels[0][v, u]) in ok for (v, u), ok in allowed.items())
    filled = sum(len(ok) >= 1 and 0 not in ok for ok in allowed.values())
    assert (labels[0] > 0).sum() == filled  # every pixel with a label nearby gets one
    direct = frame_semantic_labels(small_scan, frames=[5], fill_voxels=0)[0]
    assert ((direct > 0) <= (labels[0] > 0)).all() and (direct[direct > 0] == labels[0][direct > 0]).all()
    assert (labels[0][small_scan.depth[5] <= 0] == 0).all()


def test_frame_labels_agree_with_the_renderer():
    config = replace(PRESETS["tiny"], num_frames=6)
    spec = sample_scan_room(11, config)
    scan = build_scan(spec, config, seed=11, name="fresh")
    scene = scene_from_objects(build_room(spec))
    W, H = config.image_size
    truth = np.stack([scene.render(scan.intrinsics, pose, W, H)["semantic"] for pose in scan.poses])
    valid = scan.depth > 0
    accuracy = (frame_semantic_labels(scan)[valid] == truth[valid]).mean()
    without_fill = (frame_semantic_labels(scan, fill_voxels=0)[valid] == truth[valid]).mean()
    assert accuracy > 0.9 and accuracy > without_fill


def test_frame_label_arguments(small_scan):
    with pytest.raises(ValueError, match=r"frames=\[16\] must be a 1D sequence of frame indices in \[0, 16\)"):
        frame_semantic_labels(small_scan, frames=[16])
    with pytest.raises(ValueError, match="fill_voxels=-1"):
        frame_semantic_labels(small_scan, fill_voxels=-1)
    with pytest.raises(ValueError, match="scan must be a Scan"):
        frame_semantic_labels(small_scan.depth)
    assert frame_semantic_labels(small_scan, frames=[]).shape == (0, 72, 96)


# --- semantic metrics ------------------------------------------------------------------------------------
def test_confusion_matrix_and_iou_by_hand():
    gt = np.array([[0, 1, 1, 2], [2, 2, 3, 0]])
    pred = np.array([[3, 1, 2, 2], [2, 1, 3, 1]])
    conf = confusion_matrix(pred, gt, 4)  # void (0) ignored: 6 pixels count
    expected = np.zeros((4, 4), np.int64)
    expected[1, 1], expected[1, 2], expected[2, 2], expected[2, 1], expected[3, 3] = 1, 1, 2, 1, 1
    assert np.array_equal(conf, expected) and conf.dtype == np.int64
    iou = semantic_iou(conf)
    # class 1: TP 1, FP 1 (a 2 called 1), FN 1 -> 1/3; class 2: TP 2, FP 1, FN 1 -> 1/2; class 3: 1/1
    assert np.isnan(iou[0]) and iou[1:] == pytest.approx([1 / 3, 1 / 2, 1.0])
    assert mean_iou(pred, gt, 4) == pytest.approx((1 / 3 + 1 / 2 + 1) / 3)
    assert mean_iou(pred, gt, 4, class_ids=[1, 3]) == pytest.approx((1 / 3 + 1) / 2)
    assert pixel_accuracy(conf) == pytest.approx(4 / 6)
    assert confusion_matrix(pred, gt, 4, ignore_index=None).sum() == 8
    assert np.array_equal(confusion_matrix(torch.from_numpy(pred), torch.from_numpy(gt), 4), conf)
    assert np.array_equal(confusion_matrix(pred, torch.from_numpy(gt), 4), conf)


def test_confusion_matrix_matches_a_loop_and_handles_absent_classes():
    rng = np.random.default_rng(0)
    gt, pred = rng.integers(0, 6, 500), rng.integers(1, 6, 500)
    slow = np.zeros((6, 6), np.int64)
    for g, p in zip(gt, pred):
        if g != 0:
            slow[g, p] += 1
    assert np.array_equal(confusion_matrix(pred, gt, 6), slow)
    iou = semantic_iou(confusion_matrix(np.array([1, 1]), np.array([1, 2]), 4))
    assert iou[1] == 0.5 and iou[2] == 0.0 and np.isnan(iou[3])  # class 3: neither in gt nor predicted
    assert math.isnan(mean_iou(np.array([1]), np.array([0]), 3))
    with pytest.raises(ValueError, match=r"pred holds ids in \[0, 7\], expected \[0, 6\)"):
        confusion_matrix(np.array([7, 0]), np.array([1, 1]), 6)
    with pytest.raises(ValueError, match="same shape"):
        confusion_matrix(np.zeros(3, int), np.zeros(4, int), 6)
    with pytest.raises(ValueError, match="integer labels"):
        confusion_matrix(np.zeros(3), np.zeros(3, int), 6)
    with pytest.raises(ValueError, match="square"):
        semantic_iou(np.zeros((2, 3), np.int64))


# --- the 2D trainer --------------------------------------------------------------------------------------
def test_class_weights():
    labels = np.array([0, 1, 1, 1, 2], np.uint8)
    w = class_weights(labels, 4)
    assert w[0] == 0 and w[1] == pytest.approx(1 / math.log(1.02 + 0.75)) and w[2] == pytest.approx(1 / math.log(1.27))
    assert w[3] == pytest.approx(1 / math.log(1.02))


def params(path):
    return load_checkpoint(path)["model"]


def test_train_checkpoint_metrics_resume_and_reproducibility(tmp_path, monkeypatch):
    metrics = train_enet(DATA, tmp_path / "a", steps=3, progress=False, checkpoint_every=2)
    written = json.loads((tmp_path / "a" / "enet_metrics.json").read_text())
    assert written == json.loads(json.dumps(metrics))
    assert set(written["iou"]) == {"wall", "floor", "display", "table", "bathtub", "trashbin", "sofa", "chair",
                                   "cabinet", "bookshelf"}
    assert 0.0 <= written["miou"] <= 1.0 and 0.0 <= written["pixel_accuracy"] <= 1.0
    assert written["train_frames"] == 32 and written["frames"] == 16 and written["resumed_from"] == 0
    state = load_checkpoint(tmp_path / "a" / "enet.pt")
    assert state["step"] == 3 and len(state["extra"]["log"]) == 3 and state["kind"] == "enet"

    # interrupted after the step-2 checkpoint, then resumed: the same parameters as the straight run
    real_save = training_loop.save_checkpoint

    def save_then_stop(path, **kwargs):
        real_save(path, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(training_loop, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_enet(DATA, tmp_path / "b", steps=3, progress=False, checkpoint_every=2)
    monkeypatch.setattr(training_loop, "save_checkpoint", real_save)
    assert load_checkpoint(tmp_path / "b" / "enet.pt")["step"] == 2
    resumed = train_enet(DATA, tmp_path / "b", steps=3, progress=False, checkpoint_every=2, resume=True)
    assert resumed["resumed_from"] == 2 and load_checkpoint(tmp_path / "b" / "enet.pt")["step"] == 3
    straight, again = params(tmp_path / "a" / "enet.pt"), params(tmp_path / "b" / "enet.pt")
    assert straight.keys() == again.keys() and all(torch.equal(straight[k], again[k]) for k in straight)
    assert resumed["miou"] == metrics["miou"]

    with pytest.raises(CheckpointError, match=r"enet\.pt: .*lr: checkpoint 0\.005, given 0\.001"):
        train_enet(DATA, tmp_path / "b", steps=3, lr=1e-3, progress=False, resume=True)

    encoder = load_enet(tmp_path / "a" / "enet.pt")
    assert not encoder.training and encoder.feature_channels == 64
    images = encoder.normalize(load_scan(DATA / "val" / "val_0000.npz").color[:2])
    again = load_enet(tmp_path / "b" / "enet.pt")
    assert torch.equal(encoder.features(images), again.features(images))


def test_load_enet_refuses_other_checkpoints(tmp_path):
    save_checkpoint(tmp_path / "other.pt", model=torch.nn.Linear(2, 2), step=0, config={}, kind="sis")
    with pytest.raises(CheckpointError, match=r"other\.pt: holds a 'sis' model, expected 'enet'"):
        load_enet(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_enet(tmp_path / "none.pt")
    with pytest.raises(ValueError, match="steps=0"):
        train_enet(DATA, tmp_path / "x", steps=0, progress=False)


def test_cli_train_enet(tmp_path, capsys):
    assert main(["train", "enet", "--data-dir", str(DATA), "--out", str(tmp_path), "--steps", "1",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "val mIoU" in printed and "bookshelf" in printed
    assert (tmp_path / "enet.pt").exists() and (tmp_path / "enet_metrics.json").exists()
    assert main(["train", "enet", "--data-dir", str(tmp_path / "missing"), "--out", str(tmp_path / "new")]) == 2
    assert "dataset.json" in capsys.readouterr().err
    # a second fresh run would replace the trained encoder: refused, naming the file and the ways on
    before = (tmp_path / "enet.pt").read_bytes()
    assert main(["train", "enet", "--data-dir", str(DATA), "--out", str(tmp_path), "--steps", "1",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "enet.pt") in err and "--resume" in err and "--force" in err
    assert (tmp_path / "enet.pt").read_bytes() == before
    assert main(["train", "enet", "--data-dir", str(DATA), "--out", str(tmp_path), "--steps", "1",
                 "--no-progress", "--force"]) == 0
