"""The sparse Res-UNet: its layout against Res16UNet's, per-site outputs, equivariance to shifts by its
total stride, and gradients that reach every parameter."""

import torch

from priors3d.nn.sparse import SparseTensor, SubmanifoldConv3d, voxelize
from priors3d.nn.sparse_unet import RES16UNET34C, SparseResUNet


def scene(seed: int = 0, batch: int = 2) -> SparseTensor:
    """Two small coloured point clouds (a floor and a box), voxelised at 5 cm."""
    g = torch.Generator().manual_seed(seed)
    clouds = []
    for b in range(batch):
        floor = torch.rand(1500, 3, generator=g) * torch.tensor([1.6, 1.2, 0.0])
        box = torch.rand(800, 3, generator=g) * 0.4 + torch.tensor([0.5, 0.3, 0.0])
        clouds.append(torch.cat([floor, box]))
    points = torch.cat(clouds)
    batch_index = torch.repeat_interleave(torch.arange(batch), torch.tensor([len(c) for c in clouds]))
    colours = torch.rand(len(points), 3, generator=g) - 0.5
    tensor, _ = voxelize(points, 0.05, colours, batch_index)
    return tensor


def test_res16unet34c_has_the_public_layout():
    net = SparseResUNet(3, 32, **RES16UNET34C)
    blocks = [len(b) for b in net.encoder] + [len(b) for b in net.decoder]
    assert blocks == list(RES16UNET34C["layers"])
    assert [b[-1].conv2.out_channels for b in list(net.encoder) + list(net.decoder)] == list(RES16UNET34C["planes"])
    # the decoder concatenates each transposed convolution with the encoder level of its resolution
    assert [b[0].conv1.in_channels for b in net.decoder] == [256 + 128, 128 + 64, 96 + 32, 96 + 32]
    convs = sum(1 for m in net.modules() if isinstance(m, SubmanifoldConv3d) and m.kernel == 3)
    assert convs == 1 + 2 * sum(RES16UNET34C["layers"])  # the stem and two per BasicBlock


def test_outputs_are_per_site_and_unit_length():
    x = scene()
    out = SparseResUNet(3, 32).eval()(x)
    assert out["out"].shape == (len(x.coords), 32) and out["features"].shape == (len(x.coords), 32)
    torch.testing.assert_close(out["out"].norm(dim=1), torch.ones(len(x.coords)))


def test_shifting_a_scan_by_the_total_stride_keeps_every_feature():
    torch.manual_seed(0)
    net = SparseResUNet(3, 8).eval()
    x = scene()
    shifted = SparseTensor(x.coords + torch.tensor([0, 16, -32, 48]), x.feats)  # 16 = 2^4, four stride-2 levels
    assert torch.equal(net(x)["out"], net(shifted)["out"])


def test_every_parameter_receives_a_gradient():
    torch.manual_seed(0)
    net = SparseResUNet(3, 8).train()
    out = net(scene())["out"]
    (out[:, 0] * torch.linspace(-1, 1, len(out))).sum().backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []
