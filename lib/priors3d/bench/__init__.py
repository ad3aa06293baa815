"""Speed benchmarks that print ratios against a reference measured in the same run: :mod:`.fusion` (TSDF
fusion against Open3D's integrators) and :mod:`.backprojection` (the colour back-projection layer, all views
at once against one at a time). ``python -m priors3d bench ...`` runs them. (The data-efficient benchmark of
Chapter 5 will be :mod:`priors3d.benchmark`.)"""
