"""The Contrastive Scene Contexts pre-training model: voxel matches from point matches, the loss per
scene, and a loss that falls when the model fits one pair."""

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
