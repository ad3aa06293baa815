"""Open3D's TSDF integrators as references for :class:`priors3d.fusion.TSDFVolume`, and the fusion
benchmark behind ``python -m priors3d bench fusion``.

Open3D offers two integrators:

- ``o3d.t.geometry.VoxelBlockGrid`` (tensor API): sparse blocks allocated around the measured surface;
  signed distance along the camera's z (projective), like ours; stores TSDF normalised by the truncation.
- ``o3d.pipelines.integration.UniformTSDFVolume`` (legacy API): a dense cube of voxels, all visited
  every frame, like ours; signed distance measured along the viewing ray.

To compare voxel by voxel, the block grid is run in a frame shifted so that its voxel ``n`` (at
``n * voxel_size``) coincides with our voxel centre ``origin + (n + 0.5) * voxel_size``.

Pixel convention: Open3D looks up the depth of pixel ``floor(u), floor(v)`` (pixel centres at
half-integers), priors3d the nearest pixel ``round(u), round(v)`` (OpenCV: centres at integers). Both
references therefore receive the principal point shifted by +0.5 pixel, which makes them read the
same pixel as priors3d; without the shift their TSDF differs by up to a few tenths of a voxel on
slanted surfaces and depth edges.
"""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from ..geometry import VoxelGrid, check_intrinsics, check_pose

__all__ = ["Open3DBlockFusion", "Open3DUniformFusion", "run_fusion_benchmark"]


def _open3d_intrinsics(K) -> np.ndarray:
    """Our K with the principal point moved by +0.5 pixel (see the module docstring)."""
    K = check_intrinsics(K).copy()
    K[:2, 2] += 0.5
    return K


class Open3DBlockFusion:
    """Open3D ``VoxelBlockGrid`` TSDF fusion on the voxels of ``grid`` (CPU).

    Args:
        grid: the priors3d grid whose voxel centres the block grid's voxels are aligned with.
        trunc_voxels: truncation in voxels (Open3D's ``trunc_voxel_multiplier``).
        block_resolution: voxels per block edge.
        block_count: capacity of the block hash map.
    """

    def __init__(self, grid: VoxelGrid, trunc_voxels: float = 3.0, block_resolution: int = 8, block_count: int = 40000):
        self.grid = grid
        self.trunc = float(trunc_voxels)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1)),
            voxel_size=grid.voxel_size,
            block_resolution=block_resolution,
            block_count=block_count,
            device=o3d.core.Device("CPU:0"),
        )
        self._shift = np.eye(4)
        self._shift[:3, 3] = -(grid.origin_array + 0.5 * grid.voxel_size)

    def integrate(self, depth, K, cam_to_world, depth_max: float = 20.0) -> None:
        """Fuse one (H, W) float32 depth map (metres) seen from ``cam_to_world`` with intrinsics ``K``."""
        K = o3d.core.Tensor(_open3d_intrinsics(K), o3d.core.float64)
        extrinsic = o3d.core.Tensor(np.linalg.inv(self._shift @ check_pose(cam_to_world)), o3d.core.float64)
        image = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
        blocks = self.vbg.compute_unique_block_coordinates(image, K, extrinsic, 1.0, depth_max, self.trunc)
        self.vbg.integrate(blocks, image, K, extrinsic, 1.0, depth_max, self.trunc)

    def to_dense(self) -> tuple[np.ndarray, np.ndarray]:
        """The fused volume on ``grid``: (tsdf in voxel units, weight), each (X, Y, Z) float32; voxels
        the block grid never allocated, or that lie outside ``grid``, have weight 0."""
        coords, flat = self.vbg.voxel_coordinates_and_flattened_indices()
        idx = np.rint(coords.numpy() / self.grid.voxel_size).astype(np.int64)
        tsdf_all = self.vbg.attribute("tsdf").reshape((-1,)).numpy()
        weight_all = self.vbg.attribute("weight").reshape((-1,)).numpy()
        flat = flat.numpy()
        inside = self.grid.contains_index(idx)
        idx, flat = idx[inside], flat[inside]
        tsdf = np.full(self.grid.shape, self.trunc, dtype=np.float32)
        weight = np.zeros(self.grid.shape, dtype=np.float32)
        tsdf[tuple(idx.T)] = tsdf_all[flat] * self.trunc
        weight[tuple(idx.T)] = weight_all[flat]
        return tsdf, weight


class Open3DUniformFusion:
    """Open3D's dense ``UniformTSDFVolume``: a cube of ``resolution``^3 voxels whose edge covers the
    longest side of ``grid`` (so it visits at least as many voxels as ``grid`` holds)."""

    def __init__(self, grid: VoxelGrid, trunc_voxels: float = 3.0):
        resolution = int(max(grid.shape))
        self.volume = o3d.pipelines.integration.UniformTSDFVolume(
            length=resolution * grid.voxel_size,
            resolution=resolution,
            sdf_trunc=trunc_voxels * grid.voxel_size,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
            origin=grid.origin_array.reshape(3, 1),
        )
        self.num_voxels = resolution**3
        self._blank = None

    def integrate(self, depth, K, cam_to_world, depth_max: float = 20.0) -> None:
        """Fuse one (H, W) float32 depth map (metres)."""
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        K = _open3d_intrinsics(K)
        h, w = depth.shape
        if self._blank is None or self._blank.shape[:2] != (h, w):
            self._blank = np.zeros((h, w, 3), np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(self._blank), o3d.geometry.Image(depth),
            depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=False,
        )
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        self.volume.integrate(rgbd, intr, np.linalg.inv(check_pose(cam_to_world)))


def _time_integration(volume, frames, K) -> float:
    start = time.perf_counter()
    for depth, pose in frames:
        volume.integrate(depth, K, pose)
    return time.perf_counter() - start


def run_fusion_benchmark(num_frames: int = 100, width: int = 320, height: int = 240, voxel_size: float = 0.04,
                         rounds: int = 3, profile: bool = False, progress: bool = True) -> dict:
    """Time priors3d's fusion against Open3D's on the same frames and grid.

    The demo room (a 5 m x 5 m room, 2.8 m walls, grid with 3 voxels of margin: 5.24 x 5.24 x 3.04 m)
    is rendered once along ``num_frames`` poses; then each round integrates all frames into a fresh
    volume with priors3d, Open3D's dense UniformTSDFVolume and Open3D's sparse VoxelBlockGrid, in
    turn (alternating, so drifts in machine speed affect all alike). The best round of each is
    reported as frames per second, with the ratios ours / Open3D.

    Returns a JSON-serialisable dict of settings, frames per second, ratios and (with ``profile``) the
    top operators of one priors3d run by self CPU time.
    """
    import torch
    from tqdm.auto import tqdm

    from ..fusion import TSDFVolume
    from ..geometry import intrinsics_from_fov
    from ..synth.demo import demo_grid, demo_room, demo_trajectory
    from ..synth.scanner import MeshScene

    grid = demo_grid(voxel_size)
    K = intrinsics_from_fov(width, height, 60.0)
    scene = MeshScene([o.mesh for o in demo_room()])
    poses = demo_trajectory(num_frames)
    frames = [(scene.render(K, pose, width, height)["depth"], pose) for pose in tqdm(poses, desc="render", disable=not progress)]
    makers = {
        "priors3d": lambda: TSDFVolume(grid, trunc_voxels=3.0),
        "open3d_uniform": lambda: Open3DUniformFusion(grid, trunc_voxels=3.0),
        "open3d_block": lambda: Open3DBlockFusion(grid, trunc_voxels=3.0),
    }
    seconds = {name: [] for name in makers}
    bar = tqdm(total=rounds * len(makers), desc="integrate", disable=not progress)
    for _ in range(rounds):
        for name, make in makers.items():
            seconds[name].append(_time_integration(make(), frames, K))
            bar.update()
    bar.close()
    fps = {name: num_frames / min(times) for name, times in seconds.items()}
    result = {
        "settings": {
            "frames": num_frames, "image": [width, height], "voxel_size": voxel_size, "grid_shape": list(grid.shape),
            "grid_voxels": grid.num_voxels, "uniform_voxels": makers["open3d_uniform"]().num_voxels, "rounds": rounds,
            "torch_threads": torch.get_num_threads(),
        },
        "fps": fps,
        "seconds_per_round": seconds,
        "ratio_vs_open3d_uniform": fps["priors3d"] / fps["open3d_uniform"],
        "ratio_vs_open3d_block": fps["priors3d"] / fps["open3d_block"],
    }
    if profile:
        volume = TSDFVolume(grid)
        with torch.profiler.profile() as prof:
            _time_integration(volume, frames, K)
        ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        total = sum(e.self_cpu_time_total for e in ops)
        result["profile"] = [
            {"op": e.key, "share": e.self_cpu_time_total / total, "ms_per_frame": e.self_cpu_time_total / 1000 / num_frames}
            for e in ops[:8]
        ]
    return result
