"""Benchmarks and references: :mod:`.fusion` compares priors3d's TSDF fusion with Open3D's."""
