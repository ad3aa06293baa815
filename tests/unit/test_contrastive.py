"""Scene-context partitions against a per-point reference, and PointInfoNCE against hand computations."""

import math

import pytest
import torch

from priors3d.nn.contrastive import num_partitions, point_info_nce, scene_context_partitions


def slow_partition(anchor, other, scheme, partitions, radius=20.0, inner=2.0, outer=20.0) -> int:
    """The partition of one point around one anchor, with math's functions, point by point."""
    dx, dy, dz = (float(o - a) for o, a in zip(other, anchor))
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if scheme == "released":
        if d <= inner or dz == 0:
            return -1
        return (2 if d > outer else 0) + (1 if dz < 0 else 0)
    bins = 4 if partitions == 8 else partitions
    azimuth = math.atan2(dy, dx) % (2 * math.pi)
    part = min(int(azimuth / (2 * math.pi / bins)), bins - 1)
    return part + (bins if partitions == 8 and d >= radius else 0)


@pytest.mark.parametrize("scheme,partitions", [("angular", 1), ("angular", 2), ("angular", 4), ("angular", 8),
                                               ("released", 4)])
def test_partitions_match_a_point_by_point_reference(scheme, partitions):
    g = torch.Generator().manual_seed(0)
    xyz = torch.randint(-30, 30, (40, 3), generator=g).double()  # integer voxels: ties in dz and on bin edges
    got = scene_context_partitions(xyz, scheme, partitions)
    for i in range(len(xyz)):
        for k in range(len(xyz)):
            expected = -1 if i == k else slow_partition(xyz[i], xyz[k], scheme, partitions)
            assert int(got[i, k]) == expected, (i, k)
    p = num_partitions(scheme, partitions)
    assert set(got.unique().tolist()) <= set(range(-1, p))


def test_two_angular_partitions_split_left_from_right():
    xyz = torch.tensor([[0.0, 0, 0], [1, 1, 0], [1, -1, 0], [-1, 0.5, 5]])
    part = scene_context_partitions(xyz, "angular", 2)
    assert part[0].tolist() == [-1, 0, 1, 0]  # azimuth 45 deg, 315 deg, 153 deg around the first point


def test_point_info_nce_of_three_pairs_by_hand():
    query = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    key = torch.tensor([[0.8, 0.6], [0.0, 1.0], [1.0, 0.0]])
    tau = 0.4
    expected = 0.0
    for i in range(3):
        scores = [float(query[i] @ key[k]) / tau for k in range(3)]
        expected += -(scores[i] - math.log(sum(math.exp(s) for s in scores))) / 3
    torch.testing.assert_close(point_info_nce(query, key, tau), torch.tensor(expected))


def test_partitioned_loss_uses_only_each_partitions_negatives():
    g = torch.Generator().manual_seed(3)
    query = torch.nn.functional.normalize(torch.randn(12, 4, generator=g, dtype=torch.float64), dim=1)
    key = torch.nn.functional.normalize(torch.randn(12, 4, generator=g, dtype=torch.float64), dim=1)
    xyz = torch.randn(12, 3, generator=g, dtype=torch.float64) * 10
    part = scene_context_partitions(xyz, "angular", 8, radius=10.0)
    expected = 0.0
    for p in range(8):
        for i in range(12):
            keys = [i] + [k for k in range(12) if int(part[i, k]) == p]
            scores = torch.stack([query[i] @ key[k] / 0.07 for k in keys])
            expected += float(-(scores[0] - torch.logsumexp(scores, 0))) / (12 * 8)
    torch.testing.assert_close(point_info_nce(query, key, 0.07, part, 8), torch.tensor(expected, dtype=torch.float64))
    # one partition holding every other point is PointContrast
    everyone = torch.where(torch.eye(12, dtype=torch.bool), -1, 0)
    torch.testing.assert_close(point_info_nce(query, key, 0.07, everyone, 1), point_info_nce(query, key, 0.07))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="partitions"):
        scene_context_partitions(torch.zeros(3, 3), "angular", 3)
    with pytest.raises(ValueError, match="scheme"):
        scene_context_partitions(torch.zeros(3, 3), "polar")
    with pytest.raises(ValueError, match="inner"):
        scene_context_partitions(torch.zeros(3, 3), "released", inner=5.0, outer=4.0)
    with pytest.raises(ValueError, match="temperature"):
        point_info_nce(torch.zeros(3, 2), torch.zeros(3, 2), temperature=0.0)
    eight = scene_context_partitions(torch.randn(6, 3).double(), "angular", 8, radius=0.5)
    with pytest.raises(ValueError, match="partition_count=4"):  # ids of 8 partitions scored as 4 would drop a ring
        point_info_nce(torch.randn(6, 2), torch.randn(6, 2), 0.4, eight.clamp(min=4), 4)
