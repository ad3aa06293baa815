"""Checkpoints shared by every trainer: atomic writes, safe loading, config checks, exact resumption.

A checkpoint is one ``torch.save`` file holding a plain dict:

===================  ==========================================================================
key                  value
===================  ==========================================================================
``format``           ``"priors3d.checkpoint"`` (:data:`CHECKPOINT_FORMAT`)
``schema_version``   :data:`CHECKPOINT_SCHEMA_VERSION`
``kind``             what was trained (``"sis"``, ``"enet"``, ...); loading checks it
``config``           the run's configuration, JSON types only (dict / list / str / number / bool / None)
``step``             optimisation steps done so far (int)
``model``            ``model.state_dict()``
``optimizer``        ``optimizer.state_dict()`` or None
``rng``              ``{"torch": CPU generator state, "cuda": [per-device states]}``
``extra``            anything else the trainer keeps (JSON types or tensors), e.g. a loss log
===================  ==========================================================================

Writing is atomic (:func:`priors3d.io.atomic_write_bytes`: a temporary file in the same folder, then
``os.replace``), so an interrupted run leaves the previous checkpoint intact, never a half-written one.
Loading uses ``torch.load(..., weights_only=True)``, which unpickles only tensors and plain containers:
a checkpoint file cannot run code. Every problem (missing, truncated or corrupted file, another format
or version, a checkpoint of another kind, a configuration that differs from the caller's, weights that do
not fit the model) raises :class:`CheckpointError` naming the file.

Exact resumption: restoring model, optimizer *and* the torch random state (``restore_rng=True``)
continues a run bit for bit, provided the trainer draws its data order from the step number (as
:func:`priors3d.train.loop.run_training` requires); learning-rate schedules are functions of the step.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import torch

from ..io import atomic_write_bytes
from ..validation import check_int

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_SCHEMA_VERSION", "CheckpointError", "save_checkpoint", "add_to_checkpoint",
           "load_checkpoint", "config_differences", "seeded_path"]

CHECKPOINT_FORMAT = "priors3d.checkpoint"
CHECKPOINT_SCHEMA_VERSION = 2  # 2: records the kind; no scheduler state
_MISSING = "<missing>"


def seeded_path(out_dir, stem: str, seed: int = 0) -> Path:
    """``<out>/<stem>.pt`` for seed 0, ``<out>/<stem>_seed<seed>.pt`` otherwise: every trainer's rule, so that
    repeated runs of one configuration (to measure the spread between seeds) sit beside the first."""
    seed = check_int("seed", seed, 0)
    return Path(out_dir) / f"{stem}{'' if seed == 0 else f'_seed{seed}'}.pt"


class CheckpointError(ValueError):
    """A checkpoint file is missing, damaged, of another format or version, or of another run."""


def _json_like(value, where: str):
    """``value`` with tuples turned into lists; ValueError naming ``where`` for non-JSON types."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"config{where}={value!r}: must be a finite number (JSON has no NaN / inf)")
        return value
    if isinstance(value, (list, tuple)):
        return [_json_like(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"config{where}: key {k!r} must be a string")
            out[k] = _json_like(v, f"{where}.{k}")
        return out
    raise ValueError(f"config{where} is a {type(value).__name__}; a checkpoint's config holds JSON types only "
                     "(dict, list, str, int, float, bool, None)")


def config_differences(stored: dict, given: dict, prefix: str = "") -> list[str]:
    """Lines ``"key: checkpoint X, given Y"`` for every (nested, dotted) key whose values differ.

    Args:
        stored, given: JSON-like dicts (tuples and lists compare equal). A key present on one side
            only shows ``<missing>`` on the other. Returns: sorted list of str (empty when equal).
    """
    lines = []
    for key in sorted(set(stored) | set(given)):
        a, b = stored.get(key, _MISSING), given.get(key, _MISSING)
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            lines += config_differences(a, b, f"{name}.")
        elif json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
            lines.append(f"{name}: checkpoint {a!r}, given {b!r}")
    return lines


def _rng_state() -> dict:
    cuda = list(torch.cuda.get_rng_state_all()) if torch.cuda.is_available() else []
    return {"torch": torch.get_rng_state(), "cuda": cuda}


def save_checkpoint(path, *, model: torch.nn.Module, step: int, config: dict, kind: str, optimizer=None,
                    extra: dict | None = None) -> Path:
    """Write a checkpoint atomically (see the module docstring for its contents).

    Args:
        path: file to write (parent folders are created); conventionally ``*.pt``.
        model: the ``nn.Module`` whose ``state_dict()`` is saved.
        step: non-negative int, optimisation steps done.
        config: the run's configuration, JSON types only (tuples are stored as lists).
        kind: a non-empty string naming what was trained (``"sis"``, ``"enet"``, ...).
        optimizer: optional; its ``state_dict()`` is saved.
        extra: optional dict of JSON types and tensors (what ``torch.load(weights_only=True)`` reads).
    Returns:
        ``path`` as a Path.
    """
    if not isinstance(model, torch.nn.Module):
        raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step={step!r} must be a non-negative integer")
    if not isinstance(config, dict):
        raise ValueError(f"config must be a dict, got {type(config).__name__}")
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"kind={kind!r} must be a non-empty string naming what was trained")
    if extra is not None and not isinstance(extra, dict):
        raise ValueError(f"extra must be a dict or None, got {type(extra).__name__}")
    state = {
        "format": CHECKPOINT_FORMAT, "schema_version": CHECKPOINT_SCHEMA_VERSION, "kind": kind,
        "config": _json_like(config, ""), "step": step,
        "model": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "rng": _rng_state(), "extra": {} if extra is None else extra,
    }
    return _write_state(path, state)


def _write_state(path, state: dict) -> Path:
    """``torch.save`` of a checkpoint dict to ``path``, atomically."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def add_to_checkpoint(path, *, kind: str, **extra) -> Path:
    """Add ``extra`` items (JSON types or tensors) to the ``extra`` of the ``kind`` checkpoint at ``path``, written
    atomically; e.g. what was measured on the trained model after its last step."""
    path = Path(path)
    state = load_checkpoint(path, kind=kind)
    state["extra"] = {**state.get("extra", {}), **extra}
    return _write_state(path, state)


def _restore(path: Path, what: str, target, state) -> None:
    if state is None:
        raise CheckpointError(f"{path.name}: holds no {what} state, but a {what} was given to restore")
    try:
        target.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path.name}: the saved {what} state does not fit the given {what} ({exc})") from None


def load_checkpoint(path, *, model=None, optimizer=None, config: dict | None = None, kind: str | None = None,
                    map_location="cpu", restore_rng: bool = False) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`, optionally restoring objects from it.

    Args:
        path: the checkpoint file.
        model, optimizer: when given, their ``load_state_dict`` is called with the saved state.
        config: when given, must equal the saved config (tuples and lists compare equal); otherwise
            :class:`CheckpointError` lists every differing key with both values.
        kind: when given, must equal the saved kind (a 3D-SIS checkpoint is not an ENet one).
        map_location: where tensors are loaded (default "cpu").
        restore_rng: also restore the torch CPU (and CUDA) random state, for an exact resumption.
    Returns:
        the checkpoint dict (keys as in the module docstring).
    Raises:
        CheckpointError (a ValueError) naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path.name}: checkpoint not found (looked for {path})")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # junk bytes fail the unpickler in many ways (IndexError, struct.error, ...)
        raise CheckpointError(f"{path.name}: cannot be read, the file is truncated or corrupted "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path.name}: not a priors3d checkpoint (format {found!r}, expected "
                              f"{CHECKPOINT_FORMAT!r})")
    version = state.get("schema_version")
    if version != CHECKPOINT_SCHEMA_VERSION:
        raise CheckpointError(f"{path.name}: checkpoint schema version {version!r}, this priors3d reads version "
                              f"{CHECKPOINT_SCHEMA_VERSION}; train again to write a current checkpoint")
    if kind is not None and state.get("kind") != kind:
        raise CheckpointError(f"{path.name}: holds a {state.get('kind')!r} model, expected {kind!r}; train one "
                              f"with `python -m priors3d train {kind}`")
    if config is not None:
        if not isinstance(config, dict):
            raise ValueError(f"config must be a dict or None, got {type(config).__name__}")
        diffs = config_differences(state["config"], _json_like(config, ""))
        if diffs:
            raise CheckpointError(f"{path.name}: was written by a run with another configuration; differing "
                                  f"keys: " + "; ".join(diffs))
    if model is not None:
        _restore(path, "model", model, state["model"])
    if optimizer is not None:
        _restore(path, "optimizer", optimizer, state["optimizer"])
    if restore_rng:
        torch.set_rng_state(state["rng"]["torch"].cpu())
        if torch.cuda.is_available() and state["rng"]["cuda"]:
            torch.cuda.set_rng_state_all([s.cpu() for s in state["rng"]["cuda"]])
    return state
