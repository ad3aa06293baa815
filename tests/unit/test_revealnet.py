"""RevealNet: ResBlock, backbone shapes, completion head and crops, completion and proxy targets, losses,
completion AP on hand cases, joint training with resume, checkpoints of the wrong kind or configuration."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from priors3d.data.datasets import detection_sample, load_split
from priors3d.data.prepare import make_chunk
from priors3d.eval.detection import evaluate_completion
from priors3d.models.revealnet import (Completions, RevealNet, RevealNetBackbone, RevealNetConfig,
                                       anchors_from_amodal_boxes, proxy_target)
from priors3d.nn.blocks import MAX_IMPLICIT_PADDING, Bottleneck3d, PaddedConv3d, conv3d, stack_channels_last
from priors3d.nn.mask import CompletionHead, box_logits, box_window, mask_targets
from priors3d.train import revealnet as rn_train
from priors3d.train.checkpoint import CheckpointError

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


@pytest.fixture(scope="module")
def scans():
    return load_split(SAMPLE, "train")


def config(scans, **overrides) -> RevealNetConfig:
    small, large = anchors_from_amodal_boxes(rn_train.amodal_box_sizes(scans), scans[0].grid.voxel_size, k=6)
    return RevealNetConfig(anchors_small=small, anchors_large=large, use_color=False, **overrides)


# --- parts ----------------------------------------------------------------------------------------------
def test_resblock_of_table_4_9_halves_then_restores_width_with_instance_norm():
    block = Bottleneck3d(8, norm="instance")
    convs = [m for m in block.modules() if isinstance(m, nn.Conv3d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (8, 4, (1, 1, 1)), (4, 4, (3, 3, 3)), (4, 8, (1, 1, 1))]
    assert sum(isinstance(m, nn.InstanceNorm3d) for m in block.modules()) == 3
    x = torch.randn(2, 8, 5, 4, 6)
    assert block(x).shape == x.shape
    for p in block.body[-1].parameters():  # the last InstanceNorm's scale and shift: f(x) = 0
        nn.init.zeros_(p)
    assert torch.equal(block(x), torch.relu(x))  # what is left is the identity path


@pytest.mark.parametrize("stride", [1, 2])
def test_backbone_gives_five_maps_and_the_proxy_at_their_resolutions(stride):
    cfg = RevealNetConfig(anchors_small=[[2, 2, 2]], anchors_large=[[9, 9, 9]], use_color=True, color_channels=5,
                          combine_stride=stride)
    net = RevealNetBackbone(cfg)
    out = net(torch.randn(2, 2, 16, 8, 12), torch.randn(2, 5, 16, 8, 12))
    s = 2 * stride
    expected = {"F1": (2, 2 * cfg.stream_width, 8, 4, 6), "F2": (2, cfg.encoder_width, 16 // s, 8 // s, 12 // s),
                "F3": (2, cfg.encoder_width, 16 // s, 8 // s, 12 // s), "F4": (2, cfg.skip_width, 8, 4, 6),
                "F5": (2, cfg.decoder_width, 16, 8, 12), "proxy": (2, 1, 16, 8, 12)}
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    with pytest.raises(ValueError, match=f"multiples of {s}"):
        net(torch.randn(1, 2, 16, 8, 12 + s // 2), torch.randn(1, 5, 16, 8, 12 + s // 2))
    with pytest.raises(ValueError, match="colour"):
        net(torch.randn(1, 2, 16, 8, 12))


def test_completion_head_follows_table_4_11():
    head = CompletionHead(6, 8, width=4)
    convs = [m for m in head.modules() if isinstance(m, nn.Conv3d)]
    assert [c.kernel_size[0] for c in convs] == [9, 7, 5, 3, 1]
    assert convs[-1].out_channels == 8 and head.radius == 4 + 3 + 2 + 1
    x = torch.randn(1, 6, 7, 5, 6)
    assert head(x).shape == (1, 8, 7, 5, 6)  # every convolution keeps the resolution


@pytest.mark.parametrize("kernel", [1, 3, 7, 9, 11])
@pytest.mark.parametrize("channels_last", [False, True])
def test_convolutions_have_the_values_of_a_padded_convolution_in_either_layout(kernel, channels_last):
    """Wide kernels pad their input first; a pointwise kernel of a channels-last input is one matrix product."""
    torch.manual_seed(0)
    conv = conv3d(5, 3, kernel)
    assert isinstance(conv, PaddedConv3d) == (kernel // 2 > MAX_IMPLICIT_PADDING)
    reference = nn.Conv3d(5, 3, kernel, padding=kernel // 2)
    reference.load_state_dict(conv.state_dict())  # the same parameters under the same names
    x = torch.randn(2, 5, 6, 9, 4, dtype=torch.float64)
    x = (stack_channels_last(list(x)) if channels_last else x).requires_grad_()
    conv, reference = conv.double(), reference.double()
    out, expected = conv(x), reference(x)
    if kernel == 1 and channels_last:
        assert out.is_contiguous(memory_format=torch.channels_last_3d)  # the layout is kept
    assert out.shape == (2, 3, 6, 9, 4)  # 'same' padding: the resolution is kept
    torch.testing.assert_close(out, expected)
    # and the same gradients for the input, the kernel and the bias
    g = torch.randn_like(out)
    got = torch.autograd.grad(out, (x, conv.weight, conv.bias), g)
    want = torch.autograd.grad(expected, (x, reference.weight, reference.bias), g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("shape", [(1, 16, 30, 30, 20), (1, 4, 24, 20, 20)])  # X grown / a zero second sample
@pytest.mark.parametrize("channels_last", [False, True])
def test_a_small_single_sample_is_convolved_by_onednn_with_the_same_values(shape, channels_last):
    """torch would convolve these in its slow native loop (NATIVE_SLAB); zero-extended, oneDNN does."""
    torch.manual_seed(0)
    conv = conv3d(shape[1], 8, 3)
    reference = nn.Conv3d(shape[1], 8, 3, padding=1).double()
    reference.load_state_dict(conv.state_dict())
    x64 = torch.randn(shape, dtype=torch.float64)
    x = x64.float()
    x = (stack_channels_last(list(x)) if channels_last else x).requires_grad_()
    assert conv._native_dispatch(x)
    with torch.autograd.profiler.profile() as prof:
        out = conv(x)
    assert not any("slow_conv3d" in e.name for e in prof.function_events)
    assert "mkldnn_convolution" in {e.name.removeprefix("aten::") for e in prof.function_events}
    assert out.shape == (1, 8) + shape[2:] and out.is_contiguous(memory_format=torch.channels_last_3d) == channels_last
    x64.requires_grad_()
    expected = reference(x64)
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(expected)
    got = torch.autograd.grad(out, (x, conv.weight, conv.bias), g.float())
    want = torch.autograd.grad(expected, (x64, reference.weight, reference.bias), g)
    for a, b in zip(got, want):  # a weight-gradient entry sums ~10^4 products: float32 rounding of the sum
        # scales with its largest entries (oneDNN's AVX-512 kernels sum in another order than its AVX2 ones)
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-5 * b.abs().max().item())


def test_only_the_slow_cases_are_widened():
    conv, strided = conv3d(16, 8, 3), conv3d(16, 8, 2, stride=2)
    assert conv._native_dispatch(torch.zeros(1, 16, 30, 30, 20))
    assert not conv._native_dispatch(torch.zeros(2, 16, 30, 30, 20))  # a batch goes to oneDNN anyway
    assert not conv._native_dispatch(torch.zeros(1, 16, 30, 43, 20))  # 16 x 30 x 43 > NATIVE_SLAB
    assert not conv._native_dispatch(torch.zeros(1, 16, 5, 7, 9))  # tiny: the native loop is as fast
    assert not conv._native_dispatch(torch.zeros(1, 16, 30, 30, 20, dtype=torch.float64))
    assert not strided._native_dispatch(torch.zeros(1, 16, 30, 30, 20))  # downsampling: as fast natively


def test_wide_kernels_refuse_a_stride_they_do_not_support():
    with pytest.raises(ValueError, match="stride"):
        conv3d(4, 4, 9, stride=2)


def test_box_crops_with_full_context_equal_a_whole_volume_pass():
    torch.manual_seed(0)
    head = CompletionHead(3, 4, width=3, norm=None).double()  # no InstanceNorm: values depend on context only
    features = torch.randn(3, 30, 26, 24, dtype=torch.float64)
    boxes = torch.tensor([[2.5, 3, 4, 9, 10.2, 12], [12, 1, 0, 20, 9, 7.5], [3, 4, 5, 10, 11, 13]], dtype=torch.float64)
    classes = torch.tensor([1, 3, 0])
    whole = head(features[None])[0]
    for (lo, crop), box, c in zip(box_logits(head, (features,), boxes, classes), boxes, classes):
        wlo, whi = box_window(box, features.shape[1:])
        assert lo == wlo
        torch.testing.assert_close(crop, whole[(int(c),) + tuple(slice(a, b) for a, b in zip(wlo, whi))])
    # context 0: each box's own crop, zero-padded by the convolutions (Section 4.4.3's crop of F5)
    for (lo, crop), box, c in zip(box_logits(head, (features,), boxes, classes, context=0), boxes, classes):
        wlo, whi = box_window(box, features.shape[1:])
        alone = head(features[(slice(None),) + tuple(slice(a, b) for a, b in zip(wlo, whi))][None])[0, int(c)]
        torch.testing.assert_close(crop, alone)
    with pytest.raises(ValueError, match="context=11"):
        box_logits(head, (features,), boxes, classes, context=11)


def test_completion_target_is_the_complete_mask_inside_both_boxes():
    """m'_i(v) = m_i(v) for v in b_hat and b, else 0 (Section 4.4.3), over the predicted box's window."""
    rng = np.random.default_rng(0)
    complete = torch.from_numpy(rng.random((2, 12, 10, 8)) < 0.5)
    gt = torch.tensor([[1.0, 1, 1, 7, 6, 5], [4, 3, 2, 11, 9, 8]])
    predicted = torch.tensor([[2.0, 0.5, 1, 8, 5, 6], [5, 3, 3, 12, 10, 7]])
    matched = torch.tensor([0, 1])
    for target, box, g in zip(mask_targets(predicted, gt, matched, complete), predicted, matched):
        lo, hi = box_window(box, complete.shape[1:])
        glo, ghi = box_window(gt[g], complete.shape[1:])
        expected = np.zeros(tuple(h - l for l, h in zip(lo, hi)), np.float32)
        for v in np.ndindex(*expected.shape):  # slow reference, voxel by voxel
            x = tuple(a + b for a, b in zip(v, lo))
            inside = all(gl <= xi < gh for xi, gl, gh in zip(x, glo, ghi))
            expected[v] = float(inside and complete[g][x])
        assert np.array_equal(target.numpy(), expected)


def test_proxy_target_is_the_union_of_the_complete_objects(scans):
    sample = detection_sample(scans[0], boxes="amodal", complete_masks=True)
    union = proxy_target([sample])
    assert union.shape == (1, 1) + tuple(sample.geometry.shape[1:]) and union.dtype == torch.float32
    expected = np.zeros(scans[0].grid.shape, bool)
    for i in range(scans[0].num_instances):
        expected |= scans[0].complete_mask(i)
    assert np.array_equal(union[0, 0].numpy() > 0, expected)


# --- the model ------------------------------------------------------------------------------------------
def test_losses_of_each_variant(scans):
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (24, 24, 28), max_frames=0), boxes="amodal",
                              complete_masks=True)
    names = {"loss_rpn_cls", "loss_rpn_box", "loss_cls", "loss_box"}
    for overrides, extra in (({}, {"loss_completion", "loss_proxy"}), ({"use_proxy": False}, {"loss_completion"}),
                             ({"use_completion": False, "use_proxy": False}, set())):
        torch.manual_seed(0)
        model = RevealNet(config(scans, **overrides))
        losses = model.losses(sample, generator=torch.Generator().manual_seed(0))
        assert set(losses) == names | extra
        assert all(torch.isfinite(v) and v >= 0 for v in losses.values())
    with pytest.raises(ValueError, match="complete_masks=True"):
        RevealNet(config(scans)).losses(detection_sample(scans[0], boxes="amodal"))


def test_model_fits_one_chunk_and_completes_inside_its_boxes(scans):
    torch.manual_seed(0)
    model = RevealNet(config(scans))
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (20, 20, 28), max_frames=0), boxes="amodal",
                              complete_masks=True)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for step in range(30):
        losses = model.losses(sample, generator=torch.Generator().manual_seed(step))
        history.append({k: v.item() for k, v in losses.items()})
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    for key, factor in (("loss_rpn_cls", 0.8), ("loss_completion", 0.9), ("loss_proxy", 0.8)):
        first, last = np.mean([h[key] for h in history[:3]]), np.mean([h[key] for h in history[-3:]])
        assert last < factor * first, (key, first, last)
    out = model.predict(sample)
    assert isinstance(out, Completions) and out.proxy.shape == sample.geometry.shape[1:]
    assert out.masks.shape == (len(out.boxes),) + tuple(sample.geometry.shape[1:])
    for box, mask in zip(out.boxes, out.masks):
        lo, hi = box_window(box, mask.shape)
        outside = mask.clone()
        outside[tuple(slice(a, b) for a, b in zip(lo, hi))] = False
        assert not outside.any()


def test_predict_pads_odd_whole_scans_and_keeps_their_shape(scans):
    torch.manual_seed(0)
    model = RevealNet(config(scans, combine_stride=2))
    sample = detection_sample(make_chunk(scans[0], (0, 0, 0), (21, 19, 27), max_frames=0), boxes="amodal",
                              complete_masks=True)
    out = model.predict(sample)
    assert out.proxy.shape == (21, 19, 27)
    assert torch.all(out.boxes[:, 3:] <= torch.tensor([21.0, 19, 27]))
    assert out.masks.shape[1:] == (21, 19, 27)
    assert model.losses(sample, generator=torch.Generator().manual_seed(0))  # losses pad the same way


def test_config_round_trip_and_unknown_keys(scans):
    cfg = config(scans)
    assert RevealNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        RevealNetConfig.from_dict({**cfg.to_dict(), "depth": 3})
    with pytest.raises(ValueError, match="color_encoder"):
        RevealNet(RevealNetConfig(anchors_small=[[2, 2, 2]], anchors_large=[[9, 9, 9]], color_channels=4))


def test_amodal_anchors_split_at_any_side_above_1_125_m(scans):
    small, large = anchors_from_amodal_boxes(rn_train.amodal_box_sizes(scans), 0.08)
    assert len(small) + len(large) == 9
    assert all(max(a) * 0.08 <= 1.125 for a in small) and all(max(a) * 0.08 > 1.125 for a in large)


# --- completion AP on hand cases ------------------------------------------------------------------------
class Oracle:
    """A model that predicts given masks: the complete ground truth, edited per test."""

    def __init__(self, edit):
        self.edit = edit

    def predict(self, sample, with_masks=True):
        boxes, labels, masks = sample.boxes, sample.labels, sample.complete
        scores = torch.linspace(1.0, 0.5, len(boxes))
        return Completions(*self.edit(boxes, labels, scores, masks))


def _ap(result, kind="completion"):
    table = result[kind]
    return {name: table.ap[c, 1] for c, name in enumerate(table.class_names) if table.num_gt[c] > 0}


def test_completion_ap_on_hand_cases(scans):
    scan = scans[0]
    perfect = evaluate_completion(Oracle(lambda *a: a), [scan], progress=False)
    assert all(v == pytest.approx(1.0) for kind in ("completion", "box") for v in _ap(perfect, kind).values())
    labels = detection_sample(scan, boxes="amodal").labels.tolist()
    counts = {c: labels.count(c) for c in labels}
    missing_class = max(counts, key=counts.get)  # a class with several objects loses one
    drop = labels.index(missing_class)
    keep = [i for i in range(len(labels)) if i != drop]
    one_missing = evaluate_completion(Oracle(lambda b, l, s, m: (b[keep], l[keep], s[keep], m[keep])), [scan],
                                      progress=False)
    name = perfect["completion"].class_names[missing_class]
    n = counts[missing_class]
    assert n >= 2 and _ap(one_missing)[name] == pytest.approx((n - 1) / n)  # recall (n - 1) / n at precision 1
    assert all(v == pytest.approx(1.0) for k, v in _ap(one_missing).items() if k != name)

    def duplicate(b, l, s, m):  # a wrong copy of object 0 (IoU < 0.5), scored above every true one
        wrong = m[0].clone()
        wrong[wrong.nonzero()[::2].T.unbind()] = False  # half of its voxels: IoU 0.5, not above it
        return (torch.cat([b[:1], b]), torch.cat([l[:1], l]), torch.cat([torch.tensor([2.0]), s]),
                torch.cat([wrong[None], m]))

    dup = evaluate_completion(Oracle(duplicate), [scan], progress=False)
    name = perfect["completion"].class_names[labels[0]]
    n = counts[labels[0]]  # ranked: the false positive, then n true positives
    # the script's points from high to low recall: k TPs and the FP give (k / n, k / (k + 1)) for k = n..1,
    # the FP alone (0, 0), then the artificial (0, 1); AP = sum p_i (r_{i-1} - r_{i+1}) / 2, r_{-1} = r_0
    recall = [k / n for k in range(n, 0, -1)] + [0.0, 0.0]
    precision = [k / (k + 1) for k in range(n, 0, -1)] + [0.0, 1.0]
    padded = [recall[0]] + recall + [0.0]
    expected = sum(p * (padded[i] - padded[i + 2]) / 2 for i, p in enumerate(precision))
    assert expected < 1.0 and _ap(dup)[name] == pytest.approx(expected)


# --- training -------------------------------------------------------------------------------------------
def params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_train_resume_after_interruption_equals_straight_run(tmp_path, monkeypatch):
    recipe = rn_train.RevealNetRecipe(steps=(4,), batch_size=1, lr_decay_steps=1, checkpoint_every=1)
    kw = dict(variant="no-color", recipe=recipe, progress=False, limit_scans=2)
    straight = rn_train.train_revealnet(SAMPLE, tmp_path / "a", **kw)
    assert straight["steps"] == 4 and Path(straight["checkpoint"]).exists()
    calls = {"n": 0}
    original = RevealNet.losses

    def interrupted(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(RevealNet, "losses", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rn_train.train_revealnet(SAMPLE, tmp_path / "b", **kw)
    monkeypatch.setattr(RevealNet, "losses", original)
    resumed = rn_train.train_revealnet(SAMPLE, tmp_path / "b", resume=True, **kw)
    assert resumed["resumed_from"] == 2
    assert torch.equal(params(rn_train.load_revealnet(straight["checkpoint"])),
                       params(rn_train.load_revealnet(resumed["checkpoint"])))

    other = rn_train.RevealNetRecipe(steps=(4,), batch_size=1, lr=0.5, checkpoint_every=1)
    with pytest.raises(ValueError, match="lr"):  # another configuration is refused
        rn_train.train_revealnet(SAMPLE, tmp_path / "b", **{**kw, "recipe": other}, resume=True)
    with pytest.raises(FileExistsError, match="--resume"):  # a trained model is never replaced silently
        rn_train.train_revealnet(SAMPLE, tmp_path / "b", **kw)


def test_checkpoints_of_another_kind_are_refused(tmp_path):
    from priors3d.train import sis as sis_train

    run = sis_train.train_sis(SAMPLE, tmp_path, variant="geo", progress=False,
                              recipe=sis_train.SISRecipe(steps=(1, 1, 1), batch_size=1))
    with pytest.raises(CheckpointError, match="holds a 'sis' model, expected 'revealnet'"):
        rn_train.load_revealnet(run["checkpoint"])


def test_colour_variants_need_the_encoder(tmp_path):
    with pytest.raises(ValueError, match="train enet"):
        rn_train.train_revealnet(SAMPLE, tmp_path, variant="revealnet", recipe="quick", progress=False,
                                 enet_path=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="variant='no-colour'"):
        rn_train.train_revealnet(SAMPLE, tmp_path, variant="no-colour", progress=False)


def test_cli_trains_and_evaluates_revealnet(tmp_path, capsys):
    from priors3d.cli import main

    args = ["train", "revealnet", "--data-dir", str(SAMPLE), "--out", str(tmp_path), "--variant", "no-color",
            "--preset", "quick", "--steps", "2", "--no-progress", "--device", "auto"]
    assert main(args) == 0
    assert "RevealNet no-color: 2 steps" in capsys.readouterr().out
    assert main(args) == 2 and "--resume" in capsys.readouterr().err
    assert main(args[:-5] + ["--steps", "2,2", "--force"]) == 2
    assert "expected 1 positive integers" in capsys.readouterr().err
    assert main(["eval", "revealnet", "--data-dir", str(SAMPLE), "--models", str(tmp_path), "--out",
                 str(tmp_path / "eval"), "--variant", "no-color", "--split", "val", "--no-progress"]) == 0
    assert "semantic instance completion AP" in capsys.readouterr().out
    if not torch.cuda.is_available():
        assert main(args[:-1] + ["cuda", "--force"]) == 2 and "torch sees no CUDA device" in capsys.readouterr().err
    tables = (tmp_path / "eval" / "revealnet_tables.md").read_text()
    for title in ("Semantic instance completion AP", "Detection AP (amodal boxes)", "Instance segmentation AP"):
        assert tables.count(title) == 2  # IoU 0.25 and 0.5
    assert "Forward pass by scan size" in tables


def test_completion_ap_split_by_completeness(scans):
    from priors3d.eval.detection import ap_by_completeness

    scan = scans[0]
    frac = np.asarray(scan.completeness)
    edges = (0.0, float(np.median(frac)), 1.0)  # two bins holding objects
    low = frac <= edges[1]
    assert low.any() and (~low).any()
    perfect = evaluate_completion(Oracle(lambda *a: a), [scan], progress=False)
    rows = ap_by_completeness(perfect["instances"], perfect["completeness"], edges)
    assert [r["objects"] for r in rows] == [int(low.sum()), int((~low).sum())]
    assert all(r["map"] == pytest.approx(1.0) for r in rows)
    keep = np.flatnonzero(~low)  # predict only the more complete objects
    partial = evaluate_completion(Oracle(lambda b, l, s, m: (b[keep], l[keep], s[keep], m[keep])), [scan],
                                  progress=False)
    rows = ap_by_completeness(partial["instances"], partial["completeness"], edges)
    assert rows[0]["map"] == 0.0 and rows[1]["map"] == pytest.approx(1.0)  # no false positives leak across bins
    with pytest.raises(ValueError, match="edges"):
        ap_by_completeness(partial["instances"], partial["completeness"], (0.2, 1.0))


class _MeanAP:
    """The two fields of an AP table that :func:`rn_train.claims` reads."""

    def __init__(self, map50):
        self.thresholds, self.mean = (0.25, 0.5), np.array([np.nan, map50])


def test_goals_are_checked_on_the_means_against_the_spread_of_the_seeds():
    from priors3d.eval.detection import seed_summary

    def row(completion, box):
        return {"completion": None if completion is None else _MeanAP(completion), "box": _MeanAP(box)}

    results = {"revealnet": row(0.40, 0.60), "revealnet seed 1": row(0.36, 0.58), "no-proxy": row(0.36, 0.55),
               "no-color": row(0.20, 0.50), "no-color seed 1": row(0.10, 0.50), "no-compl": row(None, 0.61),
               "3D-SIS": row(0.10, 0.45)}
    checked = {c["claim"]: c for c in rn_train.claims(seed_summary(results, ("completion", "box"), (0.5,)))}
    assert "completion above SC + IS" not in checked  # rows that were not evaluated are skipped
    assert checked["completion mAP@0.5 >= 0.35"]["value"] == pytest.approx(0.38)  # the mean of the two seeds
    assert checked["completion mAP@0.5 >= 0.35"]["verdict"] == "holds"
    assert checked["proxy loss helps completion"]["spread"] == pytest.approx(0.04)
    assert checked["proxy loss helps completion"]["verdict"] == "holds, within the seed spread"  # gap 0.02
    colour = checked["colour helps completion"]  # 0.38 against 0.15: the wider spread of the two rows, 0.10
    assert colour["gap"] == pytest.approx(0.23) and colour["spread"] == pytest.approx(0.10)
    assert colour["verdict"] == "holds, beyond the seed spread" and colour["compared_runs"] == 2
    assert checked["detection above no compl"]["verdict"] == "does not hold, within the seed spread"  # -0.02, 0.02
    assert checked["detection above 3D-SIS"]["gap"] == pytest.approx(0.14)
    single = {k: v for k, v in results.items() if " seed " not in k}
    no_repeats = rn_train.claims(seed_summary(single, ("completion", "box"), (0.5,)))
    assert all(c["spread"] is None for c in no_repeats)
    assert {c["verdict"] for c in no_repeats} <= {"holds", "does not hold"}
    table = rn_train.claims_table(no_repeats, "test")
    assert table.count("\n| ") == len(no_repeats) + 1 and "| colour helps completion | 40.0 | no-color 20.0 |" in table


def test_repeats_of_a_variant_sit_beside_it():
    assert rn_train.checkpoint_path("m", "revealnet").name == "revealnet_revealnet.pt"
    assert rn_train.checkpoint_path("m", "revealnet", seed=1).name == "revealnet_revealnet_seed1.pt"
