"""Fitting the implicit SDF of lesson 01 to one mesh, DeepSDF-style (Section 2.1.4), on the shared loop."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from ..models.implicit import ImplicitSDF
from ..representations import check_mesh, sample_surface, signed_distance
from ..validation import check_fraction, check_int, check_positive
from .loop import Cosine, Stage, run_training

__all__ = ["fit_implicit_sdf"]


def _training_samples(mesh, num_samples, surface_fraction, noise, center, scale, rng):
    """Points (normalised, float32) and their normalised SDF, DeepSDF-style."""
    num_surface = int(round(num_samples * surface_fraction))
    num_uniform = num_samples - num_surface
    surface, _, _ = sample_surface(mesh, max(num_surface, 1), seed=int(rng.integers(2**31)))
    u_surface = (surface[:num_surface] - center) / scale
    sigmas = np.asarray(noise, dtype=np.float64)[np.arange(num_surface) % len(noise)]
    near = u_surface + rng.normal(size=u_surface.shape) * sigmas[:, None]
    uniform = rng.uniform(-1.1, 1.1, size=(num_uniform, 3))
    u = np.concatenate([near, uniform]).astype(np.float32)
    sdf = signed_distance(mesh, u.astype(np.float64) * scale + center) / scale
    return u, sdf.astype(np.float32)


def fit_implicit_sdf(
    mesh: trimesh.Trimesh,
    steps: int = 500,
    *,
    hidden: int = 128,
    num_layers: int = 4,
    num_samples: int = 100_000,
    surface_fraction: float = 0.8,
    noise=(0.05, 0.015),
    clamp: float = 0.1,
    batch_size: int = 2048,
    lr: float = 2e-3,
    seed: int = 0,
    device="cpu",
    progress: bool = True,
):
    """Fit an :class:`ImplicitSDF` to one watertight mesh, as DeepSDF does per shape (Section 2.1.4).

    Training data, drawn once (normalised units: the mesh's bounding box is centred and scaled so its
    largest half-extent is 1):

    * ``surface_fraction`` of ``num_samples`` points near the surface: area-weighted surface samples
      (:func:`sample_surface`) moved by Gaussian noise, alternating the standard deviations in
      ``noise`` (DeepSDF's variances 0.0025 and 0.00025 are these 0.05 and 0.015);
    * the rest uniform in the box [-1.1, 1.1]^3 around the shape;

    each with its exact signed distance (:func:`signed_distance`). Every step draws ``batch_size`` of
    them at random and minimises DeepSDF's clamped L1 loss

        L = mean | clamp(f(u), -δ, δ) - clamp(s, -δ, δ) |,   δ = ``clamp`` (DeepSDF: 0.1),

    which spends the network's capacity near the surface (farther than δ only the sign matters),
    with Adam and a cosine learning-rate decay from ``lr`` to ``lr / 20`` (:func:`priors3d.train.loop.run_training`).

    Args:
        mesh: a watertight trimesh.Trimesh in metres.
        steps: optimisation steps, >= 1.
        hidden, num_layers: the MLP's size (see :class:`ImplicitSDF`).
        num_samples: number of training points.
        surface_fraction: share of them near the surface, in [0, 1].
        noise: standard deviations (normalised units) of the perturbation of surface samples.
        clamp: δ in normalised units (a fraction of the shape's largest half-extent), > 0.
        batch_size: points per step.
        lr: Adam's initial learning rate.
        seed: seeds the samples, the initialisation and the batches (the global torch RNG is left
            untouched).
        device: torch device to train on.
        progress: show a ``tqdm.auto`` progress bar.
    Returns:
        (model, losses): the trained ImplicitSDF in eval mode on ``device`` (metres in, metres out),
        and the list of ``steps`` per-step losses as floats, converted to metres (``L * scale``).
    """
    mesh = check_mesh(mesh, watertight=True)
    steps = check_int("steps", steps, 1)
    num_samples = check_int("num_samples", num_samples, 1)
    batch_size = check_int("batch_size", batch_size, 1)
    clamp = check_positive("clamp", clamp, "normalised units")
    lr = check_positive("lr", lr, "a learning rate")
    check_fraction("surface_fraction", surface_fraction)
    noise = tuple(float(n) for n in np.atleast_1d(np.asarray(noise, dtype=np.float64)))
    if not noise or min(noise) < 0 or not np.isfinite(noise).all():
        raise ValueError(f"noise={noise!r} must be one or more non-negative standard deviations")
    device = torch.device(device)

    lower, upper = np.asarray(mesh.bounds[0], np.float64), np.asarray(mesh.bounds[1], np.float64)
    center = (lower + upper) / 2
    scale = float((upper - lower).max() / 2)
    if not scale > 0:
        raise ValueError(f"mesh has an empty bounding box {lower.tolist()}..{upper.tolist()}")
    rng = np.random.default_rng(seed)
    u, target = _training_samples(mesh, num_samples, surface_fraction, noise, center, scale, rng)
    u = torch.from_numpy(u).to(device)
    target = torch.from_numpy(target).to(device).clamp(-clamp, clamp)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ImplicitSDF(hidden, num_layers, center=center, scale=scale)
    model = model.to(device)
    batches = torch.Generator(device="cpu").manual_seed(seed)

    def batch(step: int):
        return torch.randint(0, len(u), (batch_size,), generator=batches).to(u.device)

    def loss(idx, stage: str, step: int) -> dict:
        return {"loss": (model.normalized_sdf(u[idx]).clamp(-clamp, clamp) - target[idx]).abs().mean()}

    run = run_training(model, torch.optim.Adam(model.parameters(), lr=lr), stages=[Stage("fit", steps)],
                       loss_fn=loss, batch_fn=batch, lr_at=Cosine(lr, steps, lr / 20), kind="implicit_sdf",
                       config={}, progress=progress, desc="fit implicit SDF", leave=False)
    return model.eval(), [row["loss"] * scale for row in run.log]


