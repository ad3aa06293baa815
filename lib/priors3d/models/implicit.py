"""The implicit signed-distance network of lesson 01: a DeepSDF for one shape (Section 2.1.4), and its
readout on a voxel grid (any resolution) and as a mesh. :func:`priors3d.train.implicit.fit_implicit_sdf`
trains it.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from ..geometry import VoxelGrid
from ..representations import marching_cubes
from ..validation import check_int, check_positive

__all__ = ["ImplicitSDF", "implicit_to_sdf", "implicit_to_mesh"]


class ImplicitSDF(torch.nn.Module):
    """An MLP that maps a 3D point to its signed distance: a DeepSDF for one shape (Section 2.1.4).

    DeepSDF (Park et al. 2019) uses 8 layers of 512 units and feeds the input again into the middle
    layer (a skip connection); this is the same design, smaller: ``num_layers`` hidden layers of
    ``hidden`` ReLU units, with the input concatenated to the input of hidden layer
    ``num_layers // 2``, and a linear output. Without a shape code it represents a single shape.

    The network works in *normalised* coordinates ``u = (x - center) / scale`` (the shape inside
    [-1, 1]^3) and predicts the SDF in those units; :meth:`forward` converts both ways, so callers use
    metres. ``center`` and ``scale`` are buffers, saved in the ``state_dict``.

    Args:
        hidden: width of each hidden layer.
        num_layers: number of hidden layers (>= 2).
        center: (3,) world point, metres, mapped to u = 0.
        scale: metres per normalised unit, > 0.

    Shapes: ``forward(xyz)`` takes (..., 3) float points in metres and returns (...) float32 signed
    distances in metres (positive outside).
    """

    def __init__(self, hidden: int = 128, num_layers: int = 4, center=(0.0, 0.0, 0.0), scale: float = 1.0):
        super().__init__()
        hidden = check_int("hidden", hidden, 1)
        num_layers = check_int("num_layers", num_layers, 1)
        if num_layers < 2:
            raise ValueError(f"num_layers={num_layers} must be at least 2 (the skip connection joins the middle)")
        center = np.asarray(center, dtype=np.float64)
        if center.shape != (3,) or not np.isfinite(center).all():
            raise ValueError(f"center={center.tolist()!r} must be 3 finite numbers (metres)")
        scale = check_positive("scale", scale, "metres")
        self.skip = num_layers // 2
        layers = []
        for i in range(num_layers):
            fan_in = 3 if i == 0 else hidden + (3 if i == self.skip else 0)
            layers.append(torch.nn.Linear(fan_in, hidden))
        self.layers = torch.nn.ModuleList(layers)
        self.out = torch.nn.Linear(hidden, 1)
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))

    def normalized_sdf(self, u: torch.Tensor) -> torch.Tensor:
        """(..., 3) normalised points -> (...) SDF in normalised units (what is trained)."""
        h = u
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, u], -1)
            h = torch.relu(layer(h))
        return self.out(h).squeeze(-1)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        if not isinstance(xyz, torch.Tensor):
            raise TypeError(f"xyz must be a torch.Tensor of shape (..., 3), got {type(xyz).__name__}")
        if xyz.shape[-1:] != (3,):
            raise ValueError(f"xyz must have shape (..., 3), got {tuple(xyz.shape)}")
        u = (xyz.to(self.center.dtype) - self.center) / self.scale
        return self.normalized_sdf(u) * self.scale


@torch.no_grad()
def implicit_to_sdf(model: torch.nn.Module, grid: VoxelGrid, batch_size: int = 65536) -> np.ndarray:
    """Evaluate an implicit SDF at every voxel centre of ``grid`` (any resolution: Section 2.1.4).

    Args:
        model: a module mapping (N, 3) float32 points in metres to (N,) signed distances in metres,
            e.g. :class:`ImplicitSDF`; it runs on the device of its first parameter.
        grid: the voxel grid.
        batch_size: points per forward pass.
    Returns:
        (X, Y, Z) float32 numpy array, metres.
    """
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"model must be a torch.nn.Module mapping (N, 3) points to (N,) distances, got {type(model).__name__}")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    batch_size = check_int("batch_size", batch_size, 1)
    param = next(model.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")
    was_training = model.training
    model.eval()
    centres = torch.from_numpy(grid.centers().reshape(-1, 3).astype(np.float32))
    out = torch.empty(len(centres), dtype=torch.float32)
    for start in range(0, len(centres), batch_size):
        chunk = centres[start:start + batch_size].to(device)
        pred = model(chunk)
        if pred.shape != (len(chunk),):
            pred = pred.reshape(-1)
            if pred.shape != (len(chunk),):
                raise ValueError(f"model returned shape {tuple(pred.shape)} for {len(chunk)} points, expected ({len(chunk)},)")
        out[start:start + batch_size] = pred.float().cpu()
    model.train(was_training)
    return out.reshape(grid.shape).numpy()


def implicit_to_mesh(model: torch.nn.Module, grid: VoxelGrid, batch_size: int = 65536) -> trimesh.Trimesh:
    """Mesh the zero level set of an implicit SDF: :func:`implicit_to_sdf` on ``grid``, then
    :func:`marching_cubes` (world coordinates, metres). A finer grid gives a finer mesh from the
    same network."""
    return marching_cubes(implicit_to_sdf(model, grid, batch_size), grid, level=0.0)
