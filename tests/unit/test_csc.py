"""The Contrastive Scene Contexts pre-training model: voxel matches from point matches, the loss per
scene, and a loss that falls when the model fits one pair."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from priors3d.data.datasets import load_split
from priors3d.data.pairs import FramePairDataset
from priors3d.io import JsonConfig
from priors3d.models.csc import CSCConfig, ContrastiveSceneContexts, pair_views
from priors3d.nn.contrastive import point_info_nce

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"
SMALL = dict(voxel_size=0.08, stem=8, planes=(8, 8, 8, 8, 8, 8, 8, 8), out_channels=8, num_matches=64)


@pytest.fixture(scope="module")
def pairs():
    return FramePairDataset(load_split(SAMPLE, "train"), min_overlap=0.1, seed=0)


def test_voxel_matches_come_from_point_matches_one_per_view0_voxel(pairs):
    samples = [pairs[0], pairs[0]]
    batch = pair_views(samples, 0.08, torch.Generator().manual_seed(0))
    v0, v1 = batch.views
    m = batch.matches
    assert len(torch.unique(m[:, 0])) == len(m)  # one match per view-0 voxel
    # every voxel match joins the voxels of some point match
    allowed = set()
    for b, s in enumerate(samples):
        c0 = torch.cat([torch.full((len(s.points[0]), 1), b), torch.floor(torch.from_numpy(s.points[0]) / 0.08).long()], 1)
        c1 = torch.cat([torch.full((len(s.points[1]), 1), b), torch.floor(torch.from_numpy(s.points[1]) / 0.08).long()], 1)
        allowed |= {(tuple(c0[p].tolist()), tuple(c1[q].tolist())) for p, q in s.matches}
    assert all((tuple(v0.coords[a].tolist()), tuple(v1.coords[c].tolist())) in allowed for a, c in m.tolist())
    # and every view-0 voxel holding a matched point has a match
    matched_sources = {tuple(v0.coords[a].tolist()) for a in m[:, 0].tolist()}
    assert matched_sources == {src for src, _ in allowed}
    assert batch.world.shape == (len(v0.coords), 3)


def test_pointcontrast_loss_is_point_info_nce_of_the_sampled_matches(pairs):
    torch.manual_seed(0)
    model = ContrastiveSceneContexts(CSCConfig(**SMALL, partitions=1)).eval()
    sample = pairs[0]
    loss = model.losses([sample], generator=torch.Generator().manual_seed(5))["loss_nce"]
    g = torch.Generator().manual_seed(5)
    batch = pair_views([sample], 0.08, g)
    rows = batch.matches
    if len(rows) > 64:
        rows = rows[torch.randperm(len(rows), generator=g)[:64]]
    q, k = (model(view)["out"] for view in batch.views)
    torch.testing.assert_close(loss, point_info_nce(q[rows[:, 0]], k[rows[:, 1]], 0.4))


@pytest.mark.parametrize("scheme,partitions", [("angular", 8), ("released", 4)])
def test_the_scene_context_loss_falls_when_fitting_one_pair(pairs, scheme, partitions):
    torch.manual_seed(0)
    model = ContrastiveSceneContexts(CSCConfig(**SMALL, scheme=scheme, partitions=partitions)).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    sample = pairs[0]
    losses = []
    for step in range(15):
        loss = model.losses([sample], generator=torch.Generator().manual_seed(step))["loss_nce"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])


def test_config_round_trips_and_refuses_bad_values():
    config = CSCConfig(partitions=4)
    assert isinstance(config, JsonConfig) and CSCConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="scheme"):
        CSCConfig(scheme="polar")
    with pytest.raises(ValueError, match="partitions"):
        CSCConfig(partitions=3)


def test_pretraining_trains_resumes_bit_identically_and_loads(tmp_path, monkeypatch):
    from priors3d.train import loop as training_loop
    from priors3d.train.checkpoint import CheckpointError, load_checkpoint
    from priors3d.train.csc import RECIPES, checkpoint_path, load_csc, train_csc

    recipe = RECIPES["quick"]
    summary = train_csc(SAMPLE, tmp_path / "a", variant="csc", recipe=recipe, progress=False)
    assert summary["steps"] == 6 and summary["pairs"] >= 1 and len(summary["final_losses"]) > 0
    assert np.isfinite(summary["final_losses"]["loss_nce"])
    state = load_checkpoint(checkpoint_path(tmp_path / "a", "csc"))
    assert state["kind"] == "csc" and state["step"] == 6 and state["config"]["model"]["partitions"] == 8

    real_save = training_loop.save_checkpoint

    def save_then_stop(path, **kwargs):  # dies right after the step-3 checkpoint
        real_save(path, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(training_loop, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_csc(SAMPLE, tmp_path / "b", variant="csc", recipe=recipe, progress=False)
    monkeypatch.setattr(training_loop, "save_checkpoint", real_save)
    torch.manual_seed(99)  # another global random state: the run must not depend on it
    resumed = train_csc(SAMPLE, tmp_path / "b", variant="csc", recipe=recipe, progress=False, resume=True)
    assert resumed["resumed_from"] == 3
    straight, again = load_csc(checkpoint_path(tmp_path / "a", "csc")), load_csc(checkpoint_path(tmp_path / "b", "csc"))
    for (name, a), b in zip(straight.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), name
    assert not straight.training and straight.config.partitions == 8

    with pytest.raises(FileExistsError, match="--resume"):
        train_csc(SAMPLE, tmp_path / "a", variant="csc", recipe=recipe, progress=False)
    with pytest.raises(CheckpointError, match="steps"):  # another recipe over the same checkpoint
        train_csc(SAMPLE, tmp_path / "a", variant="csc", recipe=dataclasses.replace(recipe, steps=(7,)),
                  progress=False, resume=True)
    with pytest.raises(ValueError, match="variant='csc-p3'"):
        train_csc(SAMPLE, tmp_path / "c", variant="csc-p3", recipe=recipe, progress=False)


def test_train_csc_takes_its_learning_rate_from_the_command_line(tmp_path, capsys):
    from priors3d.cli import main
    from priors3d.train.checkpoint import load_checkpoint
    from priors3d.train.csc import checkpoint_path

    args = ["train", "csc", "--data-dir", str(SAMPLE), "--out", str(tmp_path), "--preset", "quick", "--steps", "1",
            "--variant", "pointcontrast", "--no-progress"]
    assert main(args + ["--lr", "0.05"]) == 0
    state = load_checkpoint(checkpoint_path(tmp_path, "pointcontrast"), kind="csc")
    assert state["config"]["recipe"]["lr"] == 0.05
    assert main(args + ["--lr", "-1", "--force"]) == 2
    assert "lr=-1.0 must be a positive" in capsys.readouterr().err


def test_the_learning_rate_decays_by_0_99_every_hundredth_of_the_run():
    from priors3d.train.csc import CSCRecipe

    schedule = CSCRecipe(steps=(500,)).schedule()
    assert schedule(0) == schedule(4) == 0.1
    assert schedule(5) == pytest.approx(0.099) and schedule(499) == pytest.approx(0.1 * 0.99 ** 99)
    assert CSCRecipe(steps=(50,), decay_every=10).schedule()(25) == pytest.approx(0.1 * 0.99 ** 2)
    with pytest.raises(ValueError, match="min_overlap"):
        CSCRecipe(min_overlap=1.5)


def test_readouts_score_every_row_and_write_tables(tmp_path):
    from priors3d.io import read_json
    from priors3d.train.csc import RECIPES, evaluate_pretraining, train_csc

    train_csc(SAMPLE, tmp_path, variant="pointcontrast", recipe=RECIPES["quick"], progress=False)
    results = evaluate_pretraining(SAMPLE, tmp_path, tmp_path / "out", variants=("pointcontrast", "csc"),
                                   random_seeds=(0, 1), probe_frames=4, retrieval_pairs=4, min_overlap=0.1,
                                   progress=False)
    # csc has no checkpoint here: only the rows that exist are scored
    assert list(results) == ["random init seed 0", "random init seed 1", "pointcontrast seed 0"]
    for r in results.values():
        assert 0.0 <= r["retrieval"]["top1"] <= r["retrieval"]["within_voxel"] <= 1.0
        assert r["retrieval"]["queries"] > 0 and 0.0 <= r["probe"]["miou"] <= 1.0
        assert 0.0 <= r["instances"]["auc"] <= 1.0 and r["instances"]["pairs"] > 0
    assert results["random init seed 0"]["retrieval"] != results["random init seed 1"]["retrieval"]
    assert read_json(tmp_path / "out" / "csc_metrics.json").keys() == results.keys()
    tables = (tmp_path / "out" / "csc_tables.md").read_text()
    assert "| random init | 2 |" in tables and "| pointcontrast seed 0 |" in tables


def test_probe_views_take_frames_that_carry_a_cloud_and_label_each_voxel():
    from priors3d.data.pairs import frame_instances
    from priors3d.data.prepare import frame_point_spacing
    from priors3d.train.csc import probe_views

    scans = load_split(SAMPLE, "val")
    scan = scans[0]
    with_cloud = [n for n in range(scan.num_frames) if len(scan.frame_points(n))]
    assert len(with_cloud) < scan.num_frames  # only every k-th frame carries one
    spacing = frame_point_spacing(scan)
    views = probe_views([scan], len(with_cloud), spacing)
    assert len(views) == len(with_cloud)  # every frame with a cloud, none without
    for view, labels, instances in views:
        assert len(labels) == len(instances) == len(view.coords) and (labels > 0).any()
    assert len(probe_views([scan], 2, spacing)) == 2
    # each voxel takes its points' most frequent instance; the first view is frame with_cloud[0]
    ids = frame_instances(scan, with_cloud[0])
    assert set(views[0][2].tolist()) <= set(ids.tolist()) and (views[0][2] > 0).any() == (ids > 0).any()


def test_readout_tables_lay_out_fig_5_3_by_variant_and_matches():
    from priors3d.train.csc import readout_tables

    def row(method, variant, n, miou, within, auc=0.7):
        return {"method": method, "variant": variant, "num_matches": n, "instances": {"auc": auc},
                "retrieval": {"top1": 0.0, "within_voxel": within}, "probe": {"miou": miou, "accuracy": 0.5}}

    results = {"random init seed 0": {"method": "random init", "retrieval": {"top1": 0.0, "within_voxel": 0.01},
                                      "probe": {"miou": 0.09, "accuracy": 0.3}, "instances": {"auc": 0.55}},
               "csc n=256 seed 0": row("csc n=256", "csc", 256, 0.18, 0.02),
               "csc n=256 seed 1": row("csc n=256", "csc", 256, 0.20, 0.03),
               "csc n=1024 seed 0": row("csc n=1024", "csc", 1024, 0.21, 0.04, auc=0.75),
               "pointcontrast n=256 seed 0": row("pointcontrast n=256", "pointcontrast", 256, 0.17, 0.05)}
    tables = readout_tables(results, "val")
    probe = tables.split("### probe mIoU by matches")[1].split("###")[0]
    assert "| variant | N = 256 | N = 1024 |" in probe
    assert "| csc | 19.0 (spread 2.0) | 21.0 |" in probe and "| pointcontrast | 17.0 | - |" in probe
    assert "| csc | 2.5 (spread 1.0) | 4.0 |" in tables.split("### retrieval within 1 voxel by matches")[1]
    assert "| csc | 70.0 (spread 0.0) | 75.0 |" in tables.split("### instance grouping AUC by matches")[1]
    assert "| random init | 1 | 0.0 | 1.0 | 9.0 | 55.0 |" in tables
    # one matches count: no grid
    single = {k: v for k, v in results.items() if "1024" not in k}
    assert "by matches per scene" not in readout_tables(single, "val")
