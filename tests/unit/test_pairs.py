"""Pre-training pairs of Contrastive Scene Contexts: colours from each point's own frame, rigid random view
transforms, matches against a brute-force search, reproducible items."""

from pathlib import Path

import numpy as np
import pytest

from priors3d.data.datasets import load_split
from priors3d.data.pairs import MAX_TILT, FramePairDataset, frame_colors, match_points, random_view_transform

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


@pytest.fixture(scope="module")
def scans():
    return load_split(SAMPLE, "train")


def test_each_point_takes_the_colour_of_the_pixel_it_projects_to(scans):
    scan = scans[0]
    n = next(f for f in range(scan.num_frames) if len(scan.frame_points(f)))
    colours = frame_colors(scan, n)
    K, pose = scan.intrinsics, scan.poses[n]
    for p, colour in zip(scan.frame_points(n)[::50], colours[::50]):
        x, y, z = pose[:3, :3].T @ (p - pose[:3, 3])  # world -> camera, one point at a time
        col = min(max(int(np.floor(K[0, 0] * x / z + K[0, 2] + 0.5)), 0), scan.color.shape[2] - 1)
        row = min(max(int(np.floor(K[1, 1] * y / z + K[1, 2] + 0.5)), 0), scan.color.shape[1] - 1)
        assert (colour == scan.color[n, row, col]).all()


def test_view_transforms_are_rigid_tilt_little_and_centre_the_cloud():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3)) + [3.0, -1.0, 1.2]
    for _ in range(20):
        t = random_view_transform(points, rng)
        r = t[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        assert np.degrees(np.arccos(r[2, 2])) <= np.degrees(2 * MAX_TILT) + 1e-9  # z stays nearly up
        np.testing.assert_allclose((points @ r.T + t[:3, 3]).mean(0), 0.0, atol=1e-12)


def test_matches_agree_with_a_brute_force_search():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(0, 1, (300, 3)), rng.uniform(0, 1, (250, 3))
    matches = match_points(a, b, 0.06, rng)
    distance = np.linalg.norm(a[:, None] - b[None], axis=2)
    assert sorted(matches[:, 0].tolist()) == np.nonzero((distance <= 0.06).any(1))[0].tolist()
    assert (distance[matches[:, 0], matches[:, 1]] <= 0.06).all()


def test_items_are_reproducible_rigid_copies_of_the_world_with_close_matches(scans):
    data = FramePairDataset(scans, min_overlap=0.1, seed=3)  # the tiny sample has no pair above 30 %
    item = data[0]
    again = data[0]
    for v in range(2):
        np.testing.assert_array_equal(item.points[v], again.points[v])
        a, b = item.points[v][:40].astype(np.float64), item.world[v][:40].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(a[:, None] - a[None], axis=2),
                                   np.linalg.norm(b[:, None] - b[None], axis=2), atol=1e-4)  # rigid
        assert item.colors[v].min() >= -0.5 and item.colors[v].max() <= 0.5
    assert len(item.matches) > 0
    gaps = np.linalg.norm(item.world[0][item.matches[:, 0]] - item.world[1][item.matches[:, 1]], axis=1)
    assert gaps.max() <= data.match_radius + 1e-6
    data.set_epoch(1)
    assert not np.array_equal(data[0].points[0], item.points[0])  # a fresh augmentation each epoch


def test_frame_labels_are_the_nearest_labelled_voxel_within_one_voxel(scans):
    from priors3d.data.pairs import frame_labels

    scan = scans[0]
    points = scan.frame_points(0).astype(np.float64)
    labels = frame_labels(scan, 0)
    assert labels.shape == (len(points),) and labels.dtype == np.int64
    assert (labels > 0).mean() > 0.9  # frame points lie on the labelled surface
    labelled = np.argwhere(scan.semantic > 0)
    centres = scan.grid.index_centers(labelled)
    for p in np.linspace(0, len(points) - 1, 20).astype(int):
        d = np.linalg.norm(centres - points[p], axis=1)
        expected = scan.semantic[tuple(labelled[d.argmin()])] if d.min() <= scan.grid.voxel_size else 0
        assert labels[p] == expected


def test_frame_instances_read_the_instance_of_the_same_nearest_labelled_voxel(scans):
    from priors3d.data.pairs import frame_instances, frame_labels

    scan = scans[0]
    n = next(f for f in range(scan.num_frames) if len(scan.frame_points(f)))
    ids, labels = frame_instances(scan, n), frame_labels(scan, n)
    assert ids.shape == labels.shape and ids.dtype == np.int64
    on_object = ids > 0
    assert on_object.any() and (labels[on_object] == scan.instance_classes[ids[on_object] - 1]).all()
    assert (ids[labels <= 2] == 0).all()  # wall and floor are no instance
    labelled = np.argwhere(scan.semantic > 0)
    centres = scan.grid.index_centers(labelled)
    points = scan.frame_points(n).astype(np.float64)
    for p in np.linspace(0, len(points) - 1, 20).astype(int):
        d = np.linalg.norm(centres - points[p], axis=1)
        expected = scan.instance[tuple(labelled[d.argmin()])] if d.min() <= scan.grid.voxel_size else 0
        assert ids[p] == expected
