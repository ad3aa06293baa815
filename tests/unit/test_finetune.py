"""Fine-tuning with few labelled points (Section 5.4 in miniature): each scan's fixed list of labelled
points, the segmenter built from a pre-trained backbone, its loss over the labelled voxels, the polynomial
schedule, the read-out that resumes row by row, and the instance task: centre targets, voting-centre losses,
clustering and its mask AP."""

from pathlib import Path

import numpy as np
import pytest
import torch

from priors3d.data.datasets import load_split
from priors3d.data.labelled import LabelledFrameDataset
from priors3d.data.pairs import frame_instances, frame_labels
from priors3d.models.csc import CSCConfig, ContrastiveSceneContexts
from priors3d.classes import THING_IDS
from priors3d.models.segmenter import SegmenterConfig, SparseSegmenter, cluster_instances
from priors3d.nn.sparse import voxelize
from priors3d.train.loop import PolyDecay

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"
SMALL = dict(voxel_size=0.08, stem=8, planes=(8, 8, 8, 8, 8, 8, 8, 8))


@pytest.fixture(scope="module")
def scans():
    return load_split(SAMPLE, "train")


def _frame_lists(dataset):
    return {(dataset.scans[s].name, n): dataset._labelled[(s, n)] for s, n in dataset.frames}


def test_each_scan_labels_a_fixed_list_of_points_spread_over_its_frames(scans):
    dataset = LabelledFrameDataset(scans, 20, seed=0)
    assert dataset.labelled_points() == 20 * len(scans)
    assert len(dataset) == sum(int((np.diff(s.point_offsets) > 0).sum()) for s in scans)
    per_scan = {}
    for (name, _), rows in _frame_lists(dataset).items():
        per_scan[name] = per_scan.get(name, 0) + len(rows)
    assert set(per_scan.values()) == {20}
    # the lists do not depend on the fine-tuning seed or the epoch; another label seed draws others
    other_seed = LabelledFrameDataset(scans, 20, seed=5)
    assert all(np.array_equal(a, b) for a, b in zip(_frame_lists(dataset).values(), _frame_lists(other_seed).values()))
    relabelled = LabelledFrameDataset(scans, 20, label_seed=1)
    assert any(not np.array_equal(a, b) for a, b in zip(_frame_lists(dataset).values(), _frame_lists(relabelled).values()))
    with_labels = next(i for i, key in enumerate(dataset.frames) if len(dataset._labelled[key]))
    item = dataset[with_labels]
    s, n = dataset.frames[with_labels]
    np.testing.assert_array_equal(item.labels, frame_labels(scans[s], n)[item.labelled])
    assert item.points.shape == item.colors.shape == (len(scans[s].frame_points(n)), 3)
    assert np.abs(item.colors).max() <= 0.5
    dataset.set_epoch(1)
    np.testing.assert_array_equal(dataset[with_labels].labelled, item.labelled)
    assert not np.allclose(dataset[with_labels].points, item.points)  # a new augmentation each epoch
    everything = LabelledFrameDataset(scans, 0)
    assert everything.labelled_points() == sum(int(s.point_offsets[-1]) for s in scans)
    with pytest.raises(ValueError, match="points_per_scene=-1"):
        LabelledFrameDataset(scans, -1)


def test_the_segmenter_keeps_every_pretrained_weight_but_the_last_layer():
    torch.manual_seed(0)
    pretrained = ContrastiveSceneContexts(CSCConfig(**SMALL, out_channels=8))
    torch.manual_seed(1)
    model = SparseSegmenter.from_pretrained(pretrained)
    theirs = pretrained.backbone.state_dict()
    for name, value in model.backbone.state_dict().items():
        if name.startswith("project."):
            assert value.shape[-1] == model.config.num_classes or value.shape[0] == model.config.num_classes
        else:
            assert torch.equal(value, theirs[name]), name
    torch.manual_seed(1)
    scratch = SparseSegmenter(SegmenterConfig(**SMALL))
    assert all(torch.equal(a, b) for (k, a), b in zip(model.backbone.state_dict().items(),
                                                     scratch.backbone.state_dict().values()) if k.startswith("project."))
    assert model.backbone.normalize is False


def test_the_loss_is_cross_entropy_over_voxels_holding_a_labelled_point(scans):
    torch.manual_seed(0)
    model = SparseSegmenter(SegmenterConfig(**SMALL))
    dataset = LabelledFrameDataset(scans, 50, seed=0)
    samples = [dataset[i] for i in range(3)]
    loss = model.losses(samples)["loss_ce"]
    # the same by hand: one voxel label per labelled voxel (all its labelled points agree or the mode wins)
    points = torch.from_numpy(np.concatenate([s.points for s in samples]))
    colors = torch.from_numpy(np.concatenate([s.colors for s in samples]))
    batch = torch.repeat_interleave(torch.arange(3), torch.tensor([len(s.points) for s in samples]))
    view, inverse = voxelize(points, 0.08, colors, batch)
    logits = model(view)
    votes = {}
    offset = 0
    for s in samples:
        for row, label in zip(s.labelled + offset, s.labels):
            votes.setdefault(int(inverse[row]), []).append(int(label))
        offset += len(s.points)
    target = {v: min(set(ls), key=lambda c: (-ls.count(c), c)) for v, ls in votes.items()}
    target = {v: c for v, c in target.items() if c > 0}
    assert target, "the sample frames should hold labelled points"
    rows = torch.tensor(sorted(target))
    expected = torch.nn.functional.cross_entropy(logits[rows], torch.tensor([target[int(v)] for v in rows]))
    torch.testing.assert_close(loss, expected)
    empty = [type(s)(s.points, s.colors, s.labelled[:0], s.labels[:0], s.scan, s.frame) for s in samples]
    zero = model.losses(empty)["loss_ce"]
    assert float(zero.detach()) == 0.0 and zero.requires_grad


def test_fine_tuning_fits_the_labelled_points(scans):
    from priors3d.train.finetune import FinetuneRecipe, finetune_segmenter

    dataset = LabelledFrameDataset(scans[:1], 200, color_jitter=0.0, seed=0)
    torch.manual_seed(0)
    model = SparseSegmenter(SegmenterConfig(**SMALL))
    run = finetune_segmenter(model, dataset, FinetuneRecipe(steps=(40,), batch_size=2, lr=0.05), seed=0,
                             progress=False)
    first, last = run.log[0]["loss_ce"], np.mean([r["loss_ce"] for r in run.log[-5:]])
    assert last < 0.6 * first, (first, last)


def test_the_poly_schedule_falls_to_zero_with_power_0_9():
    schedule = PolyDecay(0.1, 100)
    assert schedule(0) == 0.1 and schedule(100) == 0.0
    assert schedule(50) == pytest.approx(0.1 * 0.5 ** 0.9)
    assert schedule.to_dict() == {"schedule": "poly", "lr": 0.1, "total": 100, "power": 0.9}
    with pytest.raises(ValueError, match="power"):
        PolyDecay(0.1, 100, power=0.0)


def test_the_readout_fine_tunes_every_row_and_resumes_at_the_first_it_has_not_written(tmp_path, monkeypatch):
    from priors3d.io import read_json
    from priors3d.train import finetune
    from priors3d.train.csc import RECIPES as PRETRAINING, train_csc

    train_csc(SAMPLE, tmp_path / "m", variant="pointcontrast", recipe=PRETRAINING["quick"], progress=False)
    kwargs = dict(variants=("pointcontrast", "csc"), random_seeds=(0,), points_per_scene=(20, 0), recipe="quick",
                  eval_frames=2, progress=False)
    real = finetune.finetune_segmenter
    calls, stop_at = [], [2]

    def stop_at_the_third_row(*args, **kw):
        if len(calls) == stop_at[0]:
            raise KeyboardInterrupt
        calls.append(kw["desc"])
        return real(*args, **kw)

    monkeypatch.setattr(finetune, "finetune_segmenter", stop_at_the_third_row)
    with pytest.raises(KeyboardInterrupt):
        finetune.finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "out", **kwargs)
    assert set(read_json(tmp_path / "out" / "finetune_metrics.json")["rows"]) == {
        "random init seed 0, 20 points", "pointcontrast seed 0, 20 points"}
    calls.clear()
    stop_at[0] = None
    results = finetune.finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "out", **kwargs)
    assert calls == ["fine-tune random init seed 0, all points", "fine-tune pointcontrast seed 0, all points"]
    # csc has no checkpoint: its rows are not there
    assert list(results) == ["random init seed 0, 20 points", "pointcontrast seed 0, 20 points",
                             "random init seed 0, all points", "pointcontrast seed 0, all points"]
    for r in results.values():
        assert 0.0 <= r["miou"] <= 1.0 and r["test_voxels"] > 0 and np.isfinite(r["final_loss"])
    assert results["random init seed 0, 20 points"]["labelled_points"] == 20 * len(load_split(SAMPLE, "train"))
    tables = (tmp_path / "out" / "finetune_tables.md").read_text()
    assert "| random init | " in tables and "| pointcontrast seed 0, all points |" in tables
    with pytest.raises(ValueError, match="another setting"):
        finetune.finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "out", **{**kwargs, "eval_frames": 3})


def test_eval_finetune_names_a_bad_argument(tmp_path, capsys):
    from priors3d.cli import main

    base = ["eval", "finetune", "--data-dir", str(SAMPLE), "--models", str(tmp_path), "--out", str(tmp_path / "o"),
            "--preset", "quick", "--no-progress"]
    assert main(base + ["--steps", "0"]) == 2
    assert "steps=0 must be" in capsys.readouterr().err
    assert main(base + ["--points", "-3"]) == 2
    assert "points_per_scene=-3" in capsys.readouterr().err
    assert main(base + ["--variant", "csc-p3"]) == 2


def test_instance_targets_point_to_the_mean_of_each_instances_labelled_points_moved_with_the_frame(scans):
    dataset = LabelledFrameDataset(scans, 200, seed=0, instances=True)
    # the centres by hand: per scan, the world mean of each instance's labelled points over all its frames
    by_hand = {}
    for s, n in dataset.frames:
        rows = dataset._labelled[(s, n)]
        for i, p in zip(frame_instances(scans[s], n)[rows], scans[s].frame_points(n)[rows].astype(np.float64)):
            if i > 0:
                by_hand.setdefault((s, int(i)), []).append(p)
    assert len(by_hand) >= 5, "the sample's labelled points should cover several instances"
    checked = 0
    for index, (s, n) in enumerate(dataset.frames):
        item = dataset[index]
        np.testing.assert_array_equal(item.instances, frame_instances(scans[s], n)[item.labelled])
        assert not item.centres[item.instances == 0].any()
        world = scans[s].frame_points(n)[item.labelled].astype(np.float64)
        for k in np.flatnonzero(item.instances > 0):
            centre = np.mean(by_hand[(s, int(item.instances[k]))], axis=0)
            # the frame moved rigidly: each point keeps its distance to its centre
            assert np.linalg.norm(item.centres[k] - item.points[item.labelled[k]]) == pytest.approx(
                np.linalg.norm(centre - world[k]), abs=1e-4)
            checked += 1
    assert checked >= 20
    assert LabelledFrameDataset(scans, 200).__getitem__(0).instances is None


def test_the_offset_losses_are_l1_and_minus_cosine_from_voxel_centres_to_instance_centres(scans):
    torch.manual_seed(0)
    model = SparseSegmenter(SegmenterConfig(**SMALL, offsets=True))
    dataset = LabelledFrameDataset(scans, 200, seed=0, instances=True)
    samples = [dataset[i] for i in range(4)]
    losses = model.losses(samples)
    points = torch.from_numpy(np.concatenate([s.points for s in samples]))
    colors = torch.from_numpy(np.concatenate([s.colors for s in samples]))
    batch = torch.repeat_interleave(torch.arange(4), torch.tensor([len(s.points) for s in samples]))
    view, inverse = voxelize(points, 0.08, colors, batch)
    _, offsets = model.outputs(view)
    votes, centre_of, offset = {}, {}, 0
    for k, s in enumerate(samples):
        for row, i, c in zip(s.labelled + offset, s.instances, s.centres):
            votes.setdefault(int(inverse[row]), []).append((k, int(i)))
            centre_of[(k, int(i))] = c
        offset += len(s.points)
    l1, cos = [], []
    for v, ids in votes.items():
        winner = min(set(ids), key=lambda key: (-ids.count(key), key[0], key[1]))
        if winner[1] == 0:
            continue
        gt = torch.from_numpy(centre_of[winner]) - (view.coords[v, 1:].float() + 0.5) * 0.08
        l1.append((offsets[v] - gt).abs().sum())
        cos.append(torch.nn.functional.cosine_similarity(offsets[v], gt, dim=0))
    assert len(l1) >= 10
    torch.testing.assert_close(losses["loss_offset"], torch.stack(l1).mean())
    torch.testing.assert_close(losses["loss_direction"], -torch.stack(cos).mean())
    assert losses["loss_ce"].requires_grad and losses["loss_offset"].requires_grad
    with pytest.raises(ValueError, match="instances=True"):
        model.losses([LabelledFrameDataset(scans, 200, seed=0)[0]])
    # an instance outvoted in every voxel it touches still has its centre looked up safely
    from priors3d.data.labelled import LabelledFrame

    outvoted = LabelledFrame(np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.03, 0.03, 0.03], [0.5, 0.5, 0.5]],
                                      np.float32), np.zeros((4, 3), np.float32), np.arange(4), np.array([5, 5, 5, 5]),
                             "toy", 0, np.array([2, 2, 7, 2]), np.full((4, 3), 0.3, np.float32))
    model.eval()  # one item of four points: BatchNorm with running statistics
    assert torch.isfinite(model.losses([outvoted])["loss_offset"])


def test_clustering_links_shifted_voxels_of_one_class_within_the_radius():
    grid = torch.stack(torch.meshgrid(*[torch.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    chair, table = THING_IDS[5], THING_IDS[1]
    # three 27-voxel blobs side by side (x = 0..2, 3..5, 6..8): chair, chair, table, plus a 4-voxel chair
    # speck far away and a wall (stuff) blob; the offsets pull each blob's voxels to its centre
    coords = torch.cat([grid, grid + torch.tensor([3, 0, 0]), grid + torch.tensor([6, 0, 0]),
                        grid[:4] + torch.tensor([20, 0, 0]), grid + torch.tensor([0, 10, 0])])
    classes = torch.tensor([chair] * 54 + [table] * 27 + [chair] * 4 + [1] * 27)
    logits = torch.full((len(coords), 11), -5.0)
    logits[torch.arange(len(coords)), classes] = 3.0
    logits[:27, chair] = 4.0
    centres = (coords.float() + 0.5).clone()
    for start in (0, 27, 54):
        centres[start:start + 27] = centres[start:start + 27].mean(0)
    offsets = (centres - (coords.float() + 0.5)) * 0.04
    groups, ids, scores = cluster_instances(coords, logits, offsets, voxel_size=0.04)
    assert sorted(map(len, groups)) == [27, 27, 27]  # the speck is below min_voxels; the wall is stuff
    assert sorted(ids.tolist()) == sorted([chair, chair, table])
    first = next(k for k, g in enumerate(groups) if 0 in g.tolist())
    assert set(groups[first].tolist()) == set(range(27)) and scores[first] == pytest.approx(4.0)
    # unshifted, the two touching chair blobs are one instance; the table next to them stays apart
    groups, ids, _ = cluster_instances(coords, logits, torch.zeros_like(offsets), voxel_size=0.04)
    assert sorted(map(len, groups)) == [27, 54] and sorted(ids.tolist()) == sorted([chair, table])
    assert len(cluster_instances(coords, logits, offsets, voxel_size=0.04, min_voxels=4)[0]) == 4


def test_instance_scores_give_perfect_predictions_an_ap_of_one():
    from priors3d.train.csc import probe_views
    from priors3d.train.finetune import instance_scores

    views = probe_views(load_split(SAMPLE, "val"), 8, 0.04, seed=0)

    class Oracle(torch.nn.Module):
        """Outputs the ground truth of the view it is given: its labels and offsets to each instance's centre."""

        def __init__(self):
            super().__init__()
            self.config = SegmenterConfig(voxel_size=0.04, offsets=True)
            self.offset_head = self.weight = torch.nn.Linear(1, 1)
            self.truth = {}

        def outputs(self, view):
            labels, instance = self.truth[id(view)]
            logits = torch.nn.functional.one_hot(labels, 11).float()
            centres = (view.coords[:, 1:].float() + 0.5) * 0.04
            offsets = torch.zeros_like(centres)
            for i in torch.unique(instance[instance > 0]):
                offsets[instance == i] = centres[instance == i].mean(0) - centres[instance == i]
            return logits, offsets

    oracle = Oracle()
    for view, labels, instance in views:
        oracle.truth[id(view)] = (labels, instance)
    scores = instance_scores(oracle, views)
    assert scores["instances"] >= 5 and scores["predictions"] >= scores["instances"] - 2
    assert scores["map50"] == pytest.approx(1.0) and scores["map25"] == pytest.approx(1.0)
    # a network that names every voxel "chair" scores below it
    scrambled = {k: (torch.where(torch.isin(lab, torch.tensor(THING_IDS)), THING_IDS[5], lab), ins)
                 for k, (lab, ins) in oracle.truth.items()}
    oracle.truth = scrambled
    assert instance_scores(oracle, views)["map50"] < 0.9


def test_the_instance_readout_scores_mask_ap_beside_miou_and_keeps_its_own_rows(tmp_path):
    from priors3d.train.finetune import finetune_readout, finetune_tables

    kwargs = dict(variants=(), random_seeds=(0,), points_per_scene=(200,), recipe="quick", eval_frames=2,
                  progress=False)
    results = finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "ins", task="instance", **kwargs)
    row = results["random init seed 0, 200 points, instances"]
    assert row["task"] == "instance" and 0.0 <= row["map50"] <= row["map25"] <= 1.0 and 0.0 <= row["miou"] <= 1.0
    assert row["instances"] > 0 and len(row["ap50"]) == len(THING_IDS)
    assert row["train_scans"] == len(load_split(SAMPLE, "train"))
    semantic = finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "sem", **kwargs)
    tables = finetune_tables({**semantic, **results}, "val")
    assert "### mIoU by labelled points" in tables and "### Instance mask mAP@0.5 by labelled points" in tables
    assert "val scans, fine-tuned on 2 train scans" in tables
    semantic_row, instance_row = "random init seed 0, 200 points |", "random init seed 0, 200 points, instances |"
    assert tables.index(semantic_row) < tables.index(instance_row)
    with pytest.raises(ValueError, match="another setting"):
        finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "sem", task="instance", **kwargs)
    with pytest.raises(ValueError, match="task='panoptic'"):
        finetune_readout(SAMPLE, tmp_path / "m", tmp_path / "x", task="panoptic", **kwargs)
