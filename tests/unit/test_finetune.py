"""Fine-tuning with few labelled points (Section 5.4 in miniature): each scan's fixed list of labelled
points, the segmenter built from a pre-trained backbone, its loss over the labelled voxels, the polynomial
schedule, and the read-out that resumes row by row."""

from pathlib import Path

import numpy as np
import pytest
import torch

from priors3d.data.datasets import load_split
from priors3d.data.labelled import LabelledFrameDataset
from priors3d.data.pairs import frame_labels
from priors3d.models.csc import CSCConfig, ContrastiveSceneContexts
from priors3d.models.segmenter import SegmenterConfig, SparseSegmenter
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
