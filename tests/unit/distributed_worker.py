"""Run under ``torchrun`` by tests/unit/test_distributed.py: a small model trained through the shared loop
(:func:`priors3d.train.detector.train_on_chunks`) on a fixed stream of items, each rank then saving what it
holds. Usage: ``torchrun --nproc_per_node W distributed_worker.py OUT BATCH STEPS``.

The model (3D convolution, InstanceNorm, a linear read-out) normalises each item on its own and its loss is
the mean over the batch's items, so W ranks with batch B must compute the gradients of one process with
batch W B: the test compares the parameters after the steps, and the gradients of the first step (saved
by a hook before the first update, after DDP's all-reduce).
"""

import sys
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.optim.optimizer import register_optimizer_step_pre_hook

from priors3d.train.detector import Recipe, train_on_chunks
from priors3d.train.distributed import init_from_env, ranks, shutdown


class Item:
    """A (1, 6, 6, 6) volume and its scalar target; ``.to`` as the chunk samples have."""

    def __init__(self, volume: torch.Tensor, target: torch.Tensor):
        self.volume, self.target = volume, target

    def to(self, device):
        return Item(self.volume.to(device), self.target.to(device))


class Items(torch.utils.data.Dataset):
    def __init__(self, count: int = 24):
        g = torch.Generator().manual_seed(7)
        self.items = [Item(torch.randn(1, 6, 6, 6, generator=g), torch.randn((), generator=g)) for _ in range(count)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.net = nn.Sequential(nn.Conv3d(1, 4, 3, bias=False), nn.InstanceNorm3d(4, affine=True), nn.ReLU())
        self.head = nn.Linear(4, 1)

    def losses(self, samples, stage, generator):
        pred = torch.stack([self.head(self.net(s.volume[None]).mean((2, 3, 4)))[0, 0] for s in samples])
        return {"loss": ((pred - torch.stack([s.target for s in samples])) ** 2).mean()}


def main(out: str, batch_size: int, steps: int) -> None:
    device = init_from_env("cpu")
    where = ranks()
    model = Toy()
    first_grads = {}

    def keep_first_gradients(optimizer, args, kwargs):  # before each update, after DDP's all-reduce
        if not first_grads:
            first_grads.update({k: v.grad.clone() for k, v in model.named_parameters()})

    register_optimizer_step_pre_hook(keep_first_gradients)
    recipe = Recipe(steps=(steps,), optimizer="sgd", lr=0.1, momentum=0.0, lr_decay_steps=0, batch_size=batch_size)
    run = train_on_chunks(model, Items(), recipe, stages=recipe.stages(), seed=0, device=device, kind="toy",
                          config={}, checkpoint=Path(out) / "toy.pt", resume=False, overwrite=True, progress=False,
                          desc="toy")
    torch.save({"params": {k: v.detach().clone() for k, v in model.named_parameters()}, "grads": first_grads,
                "log": run.log, "world_size": run.world_size}, Path(out) / f"rank{where.rank}.pt")
    if dist.is_initialized():
        dist.barrier()
    shutdown()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
