"""The sparse convolution layers against dense torch convolutions on the active set (float64, forward and
backward), the coordinate index against a Python dictionary, and voxelisation against a slow reference."""

import pytest
import torch
import torch.nn.functional as F

from priors3d.nn import sparse
from priors3d.nn.sparse import (CoordinateIndex, SparseBatchNorm, SparseConv3d, SparseConvTranspose3d, SparseReLU,
                                SparseTensor, SubmanifoldConv3d, coordinate_keys, global_pool, kernel_offsets,
                                voxel_mode, voxelize)

SHAPE = (10, 8, 6)  # even sizes: dense stride-2 convolutions drop an odd last layer


def random_sparse(channels: int, batch: int = 2, fraction: float = 0.25, seed: int = 0) -> SparseTensor:
    """A float64 sparse tensor on a random ``fraction`` of the voxels of ``batch`` volumes of SHAPE."""
    g = torch.Generator().manual_seed(seed)
    occupied = torch.rand((batch,) + SHAPE, generator=g) < fraction
    coords = torch.nonzero(occupied)
    feats = torch.randn(len(coords), channels, generator=g, dtype=torch.float64)
    return SparseTensor(coords, feats.requires_grad_())


def at_sites(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(N, C) values of a (B, C, X, Y, Z) volume at (N, 4) coordinates."""
    return volume.permute(0, 2, 3, 4, 1)[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]


def assert_same_values_and_gradients(got: torch.Tensor, expected: torch.Tensor, params) -> None:
    """``got`` equals ``expected``, and so do the gradients of both with respect to ``params``."""
    torch.testing.assert_close(got, expected)
    g = torch.randn_like(expected)
    for a, b in zip(torch.autograd.grad((got * g).sum(), params, retain_graph=True),
                    torch.autograd.grad((expected * g).sum(), params)):
        torch.testing.assert_close(a, b)


def random_coords(n: int, generator) -> torch.Tensor:
    """(n, 4) int64 coordinates: batch in [0, 3), x, y, z in [-40, 40) (negative ones included)."""
    return torch.cat([torch.randint(0, 3, (n, 1), generator=generator),
                      torch.randint(-40, 40, (n, 3), generator=generator)], dim=1)


@pytest.mark.parametrize("dense_cells", [sparse.DENSE_TABLE_CELLS, 0], ids=["dense table", "binary search"])
def test_coordinate_index_finds_every_row_and_nothing_else(monkeypatch, dense_cells):
    monkeypatch.setattr(sparse, "DENSE_TABLE_CELLS", dense_cells)
    g = torch.Generator().manual_seed(1)
    coords = torch.unique(random_coords(300, g), dim=0)
    coords = coords[torch.randperm(len(coords), generator=g)]  # rows in no particular order
    index = CoordinateIndex(coords)
    assert (index.table is not None) == (dense_cells > 0)
    table = {tuple(c.tolist()): i for i, c in enumerate(coords)}
    queries = torch.cat([coords, random_coords(200, g), coords + 100])  # the last ones outside the box
    expected = torch.tensor([table.get(tuple(q.tolist()), -1) for q in queries])
    assert torch.equal(index.lookup(queries), expected)
    assert len(torch.unique(coordinate_keys(coords))) == len(coords)


@pytest.mark.parametrize("dense_cells", [sparse.DENSE_TABLE_CELLS, 0], ids=["dense table", "binary search"])
def test_coordinates_out_of_range_and_duplicates_are_refused(monkeypatch, dense_cells):
    monkeypatch.setattr(sparse, "DENSE_TABLE_CELLS", dense_cells)
    with pytest.raises(ValueError, match="coords span"):
        coordinate_keys(torch.tensor([[0, 1 << 17, 0, 0]]))
    with pytest.raises(ValueError, match="batch"):
        coordinate_keys(torch.tensor([[-1, 0, 0, 0]]))
    with pytest.raises(ValueError, match="unique"):
        CoordinateIndex(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]))


def test_voxelize_averages_the_points_of_each_voxel_and_maps_back():
    g = torch.Generator().manual_seed(2)
    points = torch.rand(500, 3, generator=g, dtype=torch.float64) * 0.6 - 0.3
    colours = torch.rand(500, 3, generator=g, dtype=torch.float64)
    batch = torch.randint(0, 2, (500,), generator=g)
    tensor, inverse = voxelize(points, 0.1, colours, batch)
    sums, counts = {}, {}
    for p, c, b in zip(points, colours, batch):
        key = (int(b),) + tuple(int(v) for v in torch.floor(p / 0.1))
        sums[key] = sums.get(key, 0) + c
        counts[key] = counts.get(key, 0) + 1
    assert len(tensor.coords) == len(sums)
    for row, coord in enumerate(tensor.coords.tolist()):
        torch.testing.assert_close(tensor.feats[row], sums[tuple(coord)] / counts[tuple(coord)])
    expected = torch.cat([batch[:, None], torch.floor(points / 0.1).long()], dim=1)
    assert torch.equal(tensor.coords[inverse], expected)  # every point finds its own voxel


def test_voxel_mode_is_each_voxels_most_frequent_id_ties_to_the_smaller():
    g = torch.Generator().manual_seed(3)
    inverse = torch.randint(0, 7, (300,), generator=g)
    ids = torch.randint(0, 4, (300,), generator=g)
    got = voxel_mode(inverse, ids.numpy(), 8)
    for v in range(8):
        counts = torch.bincount(ids[inverse == v], minlength=4)
        expected = int(torch.nonzero(counts == counts.max())[0]) if counts.sum() else 0  # first of the largest
        assert int(got[v]) == expected
    assert voxel_mode(torch.tensor([0, 0, 1, 1]), [2, 1, 3, 3], 3).tolist() == [1, 3, 0]  # tie; an empty voxel
    assert voxel_mode(torch.zeros(0, dtype=torch.int64), [], 2).tolist() == [0, 0]
    with pytest.raises(ValueError, match="point_ids must be"):
        voxel_mode(torch.tensor([0, 1]), [1], 2)


@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_submanifold_convolution_equals_dense_conv3d_on_the_active_set(kernel):
    torch.manual_seed(0)
    x = random_sparse(4)
    conv = SubmanifoldConv3d(4, 3, kernel, bias=True).double()
    out = conv(x)
    assert torch.equal(out.coords, x.coords)
    dense = F.conv3d(x.dense(SHAPE), conv.dense_weight(), conv.bias, padding=kernel // 2)
    expected = at_sites(dense, x.coords)
    assert_same_values_and_gradients(out.feats, expected, (x.feats, conv.weight, conv.bias))


def test_strided_convolution_equals_dense_conv3d_with_stride_2():
    torch.manual_seed(0)
    x = random_sparse(3)
    conv = SparseConv3d(3, 5, bias=True).double()
    out = conv(x)
    assert out.stride == 2
    occupied = F.max_pool3d(x.dense(SHAPE).abs().sum(1, keepdim=True), 2) > 0  # cells with a site
    assert len(out.coords) == int(occupied.sum()) and len(torch.unique(coordinate_keys(out.coords))) == len(out.coords)
    dense = F.conv3d(x.dense(SHAPE), conv.dense_weight(), conv.bias, stride=2)
    expected = at_sites(dense, out.coords)
    assert_same_values_and_gradients(out.feats, expected, (x.feats, conv.weight, conv.bias))


def test_transposed_convolution_equals_dense_conv_transpose3d_on_the_finer_sites():
    torch.manual_seed(0)
    fine = random_sparse(2)
    coarse = SparseConv3d(2, 4).double()(fine)
    coarse = coarse.with_feats(torch.randn_like(coarse.feats).requires_grad_())
    up = SparseConvTranspose3d(4, 3, bias=True).double()
    out = up(coarse, fine)
    assert torch.equal(out.coords, fine.coords) and out.stride == 1
    coarse_shape = tuple(n // 2 for n in SHAPE)
    dense = F.conv_transpose3d(coarse.dense(coarse_shape), up.dense_weight(), up.bias, stride=2)
    expected = at_sites(dense, fine.coords)
    assert_same_values_and_gradients(out.feats, expected, (coarse.feats, up.weight, up.bias))


def test_negative_coordinates_fall_into_the_cell_below():
    x = SparseTensor(torch.tensor([[0, -1, -2, 3], [0, -2, -1, 2], [0, 1, 0, 0]]), torch.ones(3, 1))
    out = SparseConv3d(1, 1)(x)
    assert sorted(out.coords.tolist()) == [[0, -1, -1, 1], [0, 0, 0, 0]]


def test_a_site_without_parent_is_refused():
    coarse = SparseTensor(torch.tensor([[0, 0, 0, 0]]), torch.ones(1, 2), stride=2)
    fine = SparseTensor(torch.tensor([[0, 1, 1, 1], [0, 4, 0, 0]]), torch.ones(2, 1))
    with pytest.raises(ValueError, match="no parent"):
        SparseConvTranspose3d(2, 2)(coarse, fine)


def test_results_do_not_depend_on_the_number_of_threads():
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            torch.manual_seed(0)
            x = random_sparse(16, fraction=0.5)
            x = SparseTensor(x.coords, x.feats.detach().float().requires_grad_())
            sub, down, up = SubmanifoldConv3d(16, 16), SparseConv3d(16, 16), SparseConvTranspose3d(16, 16)
            out = up(down(sub(x)), x)
            loss = (out.feats ** 2).sum()
            results.append([out.feats.detach()] + list(torch.autograd.grad(loss, (x.feats, sub.weight, up.weight))))
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_batch_norm_normalises_over_the_occupied_sites_only():
    x = random_sparse(3, fraction=0.1)
    x = x.with_feats(x.feats.detach() * 4 + 7)
    out = SparseReLU()(SparseBatchNorm(3).double()(x))
    normed = SparseBatchNorm(3).double()(x).feats
    torch.testing.assert_close(normed.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(normed.var(0, unbiased=False), torch.ones(3, dtype=torch.float64), atol=1e-4, rtol=0)
    assert bool((out.feats >= 0).all()) and torch.equal(out.coords, x.coords)


def test_global_pool_reduces_each_scan_apart():
    x = random_sparse(3)
    for mode, reduce in (("mean", lambda r: r.mean(0)), ("max", lambda r: r.max(0).values)):
        pooled = global_pool(x, mode)
        assert pooled.shape == (2, 3)
        for b in range(2):
            torch.testing.assert_close(pooled[b], reduce(x.feats[x.coords[:, 0] == b]))


def test_layers_refuse_bad_arguments():
    with pytest.raises(ValueError, match="odd"):
        SubmanifoldConv3d(2, 2, kernel=2)
    with pytest.raises(ValueError, match="input channels"):
        SubmanifoldConv3d(3, 2)(random_sparse(2))
    with pytest.raises(ValueError, match="one level finer"):
        SparseConvTranspose3d(2, 2)(random_sparse(2), random_sparse(2))


@pytest.mark.parametrize("dense_cells", [sparse.DENSE_TABLE_CELLS, 0], ids=["dense table", "binary search"])
def test_neighbours_are_the_lookups_of_the_moved_sites(monkeypatch, dense_cells):
    monkeypatch.setattr(sparse, "DENSE_TABLE_CELLS", dense_cells)
    g = torch.Generator().manual_seed(4)
    coords = torch.unique(random_coords(400, g), dim=0)
    index = CoordinateIndex(coords)
    offsets = torch.cat([kernel_offsets(5), torch.tensor([[3, 0, -7]])])  # the last one beyond the table's margin
    found = index.neighbours(offsets)
    expected = torch.stack([index.lookup(coords + torch.cat([torch.zeros(1, dtype=torch.int64), o])) for o in offsets])
    assert found.shape == (len(offsets), len(coords)) and torch.equal(found, expected)
    assert (found >= 0).sum() > len(coords)  # the sites do have neighbours, not just themselves


def test_sparse_benchmark_and_cli_on_a_sample_scan(tmp_path, capsys):
    import importlib.util
    import json
    import shutil
    from pathlib import Path

    from priors3d.bench.sparse import run_sparse_benchmark
    from priors3d.cli import main

    sample = Path(__file__).resolve().parents[2] / "data_small" / "scans" / "train"
    (tmp_path / "test").mkdir()
    for suffix in (".npz", ".json"):
        shutil.copy(sorted(sample.glob("*.npz"))[0].with_suffix(suffix), tmp_path / "test")
    result = run_sparse_benchmark(data_dir=tmp_path, channels=4, voxel_size=0.08, rounds=1)
    assert result["settings"]["voxels"] > 100 and result["seconds"]["priors3d_cached_map"] > 0
    if importlib.util.find_spec("spconv") is not None:  # installed by `make bench-deps`
        assert result["max_abs_difference"] < 1e-5 and set(result["ratios"]) == {"with_map", "cached_map"}
    else:
        assert result["ratios"] == {} and result["spconv_backward"] == "spconv not installed"
    out = tmp_path / "sparse.json"
    assert main(["bench", "sparse", "--data-dir", str(tmp_path), "--channels", "4", "--rounds", "1",
                 "--json", str(out)]) == 0
    assert "kernel map reused" in capsys.readouterr().out
    assert json.loads(out.read_text())["settings"]["channels"] == 4
    assert main(["bench", "sparse", "--data-dir", str(tmp_path), "--rounds", "0"]) == 2
