"""Mixed precision: the dense trainers run under bfloat16 autocast (on CUDA in practice; here on the CPU,
which runs the same model code through autocast's casts), the sparse pre-training stays float32, and on
the CPU the loop never autocasts, so CPU results do not depend on it."""

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from priors3d.train import completion as compl
from priors3d.train import csc as csc_train
from priors3d.train import loop
from priors3d.train import revealnet as rn_train
from priors3d.train import sis as sis_train

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


@pytest.fixture
def cpu_autocast(monkeypatch):
    """Make the loop's autocast run on the CPU when a trainer asks for it; records each request."""
    asked = []

    def context(model, mixed_precision):
        asked.append(mixed_precision)
        return (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if mixed_precision else loop.contextlib.nullcontext

    monkeypatch.setattr(loop, "autocast_context", context)
    return asked


def test_the_loop_autocasts_only_on_a_gpu():
    model = torch.nn.Linear(2, 2)
    with loop.autocast_context(model, True)():
        assert not torch.is_autocast_enabled("cpu") and not torch.is_autocast_enabled("cuda")
        assert model(torch.ones(1, 2)).dtype == torch.float32


@pytest.mark.parametrize("trainer", ["sis", "revealnet", "completion"])
def test_dense_trainers_train_under_bfloat16_autocast(tmp_path, cpu_autocast, trainer):
    if trainer == "sis":
        s = sis_train.train_sis(SAMPLE, tmp_path, variant="geo", progress=False, limit_scans=2,
                                recipe=sis_train.SISRecipe(steps=(1, 1, 2), batch_size=1, lr_decay_steps=0))
    elif trainer == "revealnet":
        s = rn_train.train_revealnet(SAMPLE, tmp_path, variant="no-color", progress=False, limit_scans=2,
                                     recipe=rn_train.RevealNetRecipe(steps=(2,), batch_size=1, lr_decay_steps=0))
    else:
        s = compl.train_completion(SAMPLE, tmp_path, network="shape", recipe="quick", progress=False)
    assert cpu_autocast == [True]
    losses = {k: v for k, v in s["final_losses"].items() if k.startswith("loss")}
    assert losses and all(math.isfinite(v) for v in losses.values())


def test_the_sparse_pre_training_stays_in_float32(tmp_path, cpu_autocast):
    csc_train.train_csc(SAMPLE, tmp_path, variant="pointcontrast", progress=False,
                        recipe=dataclasses.replace(csc_train.RECIPES["quick"], steps=(1,)))
    assert cpu_autocast == [False]
