"""Checkpoints: atomic writes, every error path, and a bit-identical resumption of training."""

import os

import numpy as np
import pytest
import torch
from torch import nn

import priors3d.io
from priors3d.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_SCHEMA_VERSION,
    CheckpointError,
    config_differences,
    load_checkpoint,
    save_checkpoint,
)

CONFIG = {"lr": 0.01, "sizes": (4, 8), "model": {"width": 8, "dropout": 0.5}, "name": "tiny"}


def tiny_model() -> nn.Module:
    return nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Dropout(0.5), nn.Linear(8, 2))


def make_run(seed=0):
    torch.manual_seed(seed)
    model = tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=0.01)
    return model, optimizer


def train_steps(model, optimizer, start, stop):
    """Data and learning rate of step t depend only on t; dropout draws from the global torch RNG."""
    for t in range(start, stop):
        for group in optimizer.param_groups:
            group["lr"] = 0.01 * 0.7**t
        g = torch.Generator().manual_seed(100 + t)
        x, y = torch.randn(16, 4, generator=g), torch.randint(0, 2, (16,), generator=g)
        loss = nn.functional.cross_entropy(model(x), y)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_resume_is_bit_identical(tmp_path):
    straight = make_run()
    train_steps(*straight, 0, 4)

    first = make_run()
    train_steps(*first, 0, 2)
    path = save_checkpoint(tmp_path / "run.pt", model=first[0], optimizer=first[1], step=2,
                           config=CONFIG, kind="tiny", extra={"log": [1.0, 0.5], "tensor": torch.arange(3)})
    torch.manual_seed(12345)  # a different RNG state: restore_rng must bring back the saved one
    second = make_run(seed=7)  # different initial weights, overwritten by the checkpoint
    state = load_checkpoint(path, model=second[0], optimizer=second[1], config=CONFIG, kind="tiny",
                            restore_rng=True)
    assert state["step"] == 2 and state["extra"]["log"] == [1.0, 0.5]
    assert torch.equal(state["extra"]["tensor"], torch.arange(3))
    train_steps(*second, 2, 4)
    for a, b in zip(straight[0].state_dict().values(), second[0].state_dict().values()):
        assert torch.equal(a, b)


def test_without_restore_rng_the_random_state_is_left_alone(tmp_path):
    model = tiny_model()
    torch.manual_seed(1)
    saved = torch.get_rng_state()
    save_checkpoint(tmp_path / "a.pt", model=model, step=0, config={}, kind="tiny")
    torch.manual_seed(2)
    current = torch.get_rng_state()
    load_checkpoint(tmp_path / "a.pt", model=model)
    assert torch.equal(torch.get_rng_state(), current)
    load_checkpoint(tmp_path / "a.pt", restore_rng=True)
    assert torch.equal(torch.get_rng_state(), saved)


def test_contents_and_atomic_write(tmp_path, monkeypatch):
    model = tiny_model()
    path = save_checkpoint(tmp_path / "sub" / "c.pt", model=model, step=3, config=CONFIG, kind="tiny")
    state = load_checkpoint(path)
    assert state["format"] == CHECKPOINT_FORMAT and state["schema_version"] == CHECKPOINT_SCHEMA_VERSION
    assert state["config"]["sizes"] == [4, 8]  # tuples are stored as lists
    assert state["optimizer"] is None and state["kind"] == "tiny" and state["extra"] == {}
    assert set(state["model"]) == set(model.state_dict())
    before = path.read_bytes()

    def interrupted_rename(src, dst):  # the run dies after writing the temporary file, before the rename
        raise KeyboardInterrupt

    monkeypatch.setattr(priors3d.io.os, "replace", interrupted_rename)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, model=model, step=4, config=CONFIG, kind="tiny")
    assert path.read_bytes() == before  # the previous checkpoint is intact
    assert os.listdir(path.parent) == ["c.pt"]  # and no temporary file is left behind


def test_missing_truncated_and_corrupted_files(tmp_path):
    with pytest.raises(CheckpointError, match=r"nothere\.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "nothere.pt")
    path = save_checkpoint(tmp_path / "c.pt", model=tiny_model(), step=1, config=CONFIG, kind="tiny")
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.pt: cannot be read, the file is truncated or corrupted"):
        load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "noise.pt").write_bytes(bytes(range(256)) * 8)
    with pytest.raises(CheckpointError, match=r"noise\.pt: cannot be read"):
        load_checkpoint(tmp_path / "noise.pt")
    assert issubclass(CheckpointError, ValueError)


class NotAllowed:  # an arbitrary object: weights_only loading must refuse to unpickle it
    pass


def test_wrong_format_version_and_unsafe_content(tmp_path):
    torch.save({"format": "someone.else", "schema_version": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt: not a priors3d checkpoint \(format 'someone.else'"):
        load_checkpoint(tmp_path / "other.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match=r"tensor\.pt: not a priors3d checkpoint"):
        load_checkpoint(tmp_path / "tensor.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "schema_version": CHECKPOINT_SCHEMA_VERSION + 1}, tmp_path / "new.pt")
    with pytest.raises(CheckpointError, match=rf"new\.pt: checkpoint schema version {CHECKPOINT_SCHEMA_VERSION + 1}"):
        load_checkpoint(tmp_path / "new.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "payload": NotAllowed()}, tmp_path / "unsafe.pt")
    with pytest.raises(CheckpointError, match=r"unsafe\.pt: cannot be read"):
        load_checkpoint(tmp_path / "unsafe.pt")


def test_config_mismatch_lists_every_differing_key(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", model=tiny_model(), step=1, config=CONFIG, kind="tiny")
    load_checkpoint(path, config={**CONFIG, "sizes": [4, 8]})  # lists and tuples compare equal
    other = {"lr": 0.02, "sizes": (4, 8), "model": {"width": 16, "dropout": 0.5}, "extra_key": True}
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, config=other)
    message = str(info.value)
    assert message.startswith("c.pt: ")
    for line in ("lr: checkpoint 0.01, given 0.02", "model.width: checkpoint 8, given 16",
                 "name: checkpoint 'tiny', given '<missing>'", "extra_key: checkpoint '<missing>', given True"):
        assert line in message
    assert "dropout" not in message and "sizes" not in message
    assert config_differences({"a": {"b": 1}}, {"a": {"b": 1}}) == []


def test_state_that_does_not_fit_and_bad_arguments(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", model=tiny_model(), step=1, config={}, kind="tiny")
    with pytest.raises(CheckpointError, match=r"c\.pt: the saved model state does not fit the given model"):
        load_checkpoint(path, model=nn.Linear(4, 2))
    with pytest.raises(CheckpointError, match=r"c\.pt: holds no optimizer state"):
        load_checkpoint(path, optimizer=torch.optim.SGD(tiny_model().parameters(), lr=0.1))
    with pytest.raises(ValueError, match=r"config\.bad is a set"):
        save_checkpoint(tmp_path / "d.pt", model=tiny_model(), step=0, config={"bad": {1, 2}}, kind="tiny")
    with pytest.raises(ValueError, match=r"config\.x=nan"):
        save_checkpoint(tmp_path / "d.pt", model=tiny_model(), step=0, config={"x": float("nan")}, kind="tiny")
    with pytest.raises(ValueError, match=r"step=-1"):
        save_checkpoint(tmp_path / "d.pt", model=tiny_model(), step=-1, config={}, kind="tiny")
    with pytest.raises(ValueError, match=r"model must be a torch.nn.Module"):
        save_checkpoint(tmp_path / "d.pt", model={"w": 1}, step=0, config={}, kind="tiny")
    assert not (tmp_path / "d.pt").exists()


def test_another_kind_is_refused_and_kind_is_required(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", model=tiny_model(), step=1, config={}, kind="sis")
    assert load_checkpoint(path, kind="sis")["kind"] == "sis"
    with pytest.raises(CheckpointError, match=r"c\.pt: holds a 'sis' model, expected 'enet'"):
        load_checkpoint(path, kind="enet")
    with pytest.raises(ValueError, match="kind"):
        save_checkpoint(tmp_path / "d.pt", model=tiny_model(), step=1, config={}, kind="")


def test_tiny_or_random_files_are_named_not_a_traceback(tmp_path):
    """One byte, random bytes of many lengths (some made the unpickler raise IndexError or struct.error)."""
    rng = np.random.default_rng(0)
    path = tmp_path / "junk.pt"
    for size in [1, 2, 3, 8, 64, 1000, 100_000]:
        for _ in range(20):
            path.write_bytes(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
            with pytest.raises(CheckpointError, match=r"junk\.pt: "):
                load_checkpoint(path)
