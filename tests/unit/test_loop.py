"""The shared training loop: stages, schedules, the step log, checkpoints of a kind, exact resumption."""

import math

import pytest
import torch
from torch import nn

import priors3d.train.loop as loop
from priors3d.train.checkpoint import CheckpointError, load_checkpoint
from priors3d.train.loop import (ConstantThenDecay, Cosine, Stage, WarmupCosine, CheckpointExistsError, run_training,
                                 stage_of, stages_from_steps)

STAGES = [Stage("first", 2), Stage("second", 3)]


def make():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 8), nn.Dropout(0.3), nn.Linear(8, 1))
    return model, torch.optim.Adam(model.parameters(), lr=0.1)


def batch(step):
    g = torch.Generator().manual_seed(step)
    return torch.randn(8, 3, generator=g), torch.randn(8, 1, generator=g)


def losses(model):
    def fn(data, stage, step):
        x, y = data
        out = {"fit": ((model(x) - y) ** 2).mean()}
        if stage == "second":
            out["size"] = 0.01 * sum((p ** 2).sum() for p in model.parameters())
        return out
    return fn


def run(path, **kwargs):
    model, opt = make()
    result = run_training(model, opt, stages=STAGES, loss_fn=losses(model), batch_fn=batch, kind="toy",
                          config={"a": 1}, checkpoint=path, checkpoint_every=2, progress=False,
                          lr_at=ConstantThenDecay(0.1, 5, 2), **kwargs)
    return model, result


def test_stages_log_and_schedule(tmp_path):
    model, result = run(tmp_path / "c.pt")
    assert [r["stage"] for r in result.log] == ["first"] * 2 + ["second"] * 3
    assert [r["step"] for r in result.log] == [1, 2, 3, 4, 5]
    assert "size" not in result.log[1] and "size" in result.log[2] and result.log[0]["seconds"] >= 0
    assert set(result.stage_seconds) == {"first", "second"} and result.resumed_from == 0
    state = load_checkpoint(tmp_path / "c.pt", kind="toy")
    assert state["step"] == 5 and len(state["extra"]["log"]) == 5
    assert [g["lr"] for g in state["optimizer"]["param_groups"]] == [pytest.approx(0.01)]
    assert stage_of(1, STAGES).name == "first" and stage_of(2, STAGES).name == "second"
    assert stage_of(99, STAGES).name == "second"


def test_resume_after_interruption_is_bit_identical(tmp_path, monkeypatch):
    straight, _ = run(tmp_path / "a.pt")
    real_save = loop.save_checkpoint
    saves = {"n": 0}

    def save_then_stop(path, **kwargs):  # dies right after the checkpoint of step 2 (end of stage one)
        real_save(path, **kwargs)
        saves["n"] += 1
        if saves["n"] == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b.pt")
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    torch.manual_seed(123)  # another global RNG state: dropout must continue from the saved one
    resumed, result = run(tmp_path / "b.pt", resume=True)
    assert result.resumed_from == 2 and len(result.log) == 5
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)


def test_refuses_to_replace_a_checkpoint_and_checks_kind_and_config(tmp_path):
    run(tmp_path / "c.pt")
    before = (tmp_path / "c.pt").read_bytes()
    with pytest.raises(CheckpointExistsError, match=r"c\.pt already holds .*--resume.*--force"):
        run(tmp_path / "c.pt")
    assert (tmp_path / "c.pt").read_bytes() == before
    run(tmp_path / "c.pt", overwrite=True)
    model, opt = make()
    with pytest.raises(CheckpointError, match="holds a 'toy' model, expected 'other'"):
        run_training(model, opt, stages=STAGES, loss_fn=losses(model), batch_fn=batch, kind="other",
                     config={"a": 1}, checkpoint=tmp_path / "c.pt", resume=True, progress=False)
    with pytest.raises(CheckpointError, match="a: checkpoint 1, given 2"):
        run_training(model, opt, stages=STAGES, loss_fn=losses(model), batch_fn=batch, kind="toy",
                     config={"a": 2}, checkpoint=tmp_path / "c.pt", resume=True, progress=False)


def test_stage_lengths_and_schedules():
    assert stages_from_steps(["rpn", "cls"], [3, 4]) == [Stage("rpn", 3), Stage("cls", 4)]
    with pytest.raises(ValueError, match=r"steps=\[3\] gives 1 stage lengths; this model trains in 2"):
        stages_from_steps(["rpn", "cls"], [3])
    with pytest.raises(ValueError, match="must be an integer >= 1"):
        Stage("rpn", 0)
    assert [ConstantThenDecay(1e-3, 4, 1)(t) for t in range(4)] == [1e-3, 1e-3, 1e-3, 1e-3 / 10]
    warm = WarmupCosine(1.0, 100, 0.05)
    assert warm(0) == pytest.approx(0.2) and warm(4) == pytest.approx(1.0) and warm(99) < 0.01
    cos = Cosine(1.0, 10, 0.1)
    assert cos(0) == pytest.approx(1.0) and cos(10) == pytest.approx(0.1) and cos(5) == pytest.approx(0.55)
    assert not math.isnan(warm(1000))
