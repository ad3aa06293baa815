"""The frozen 2D encoder's features of each colour frame, computed once and kept (memory and disk).

3D-SIS and RevealNet back-project the features of a 2D encoder that is trained first and then frozen
(Section 3.5.1), so a frame's features never change during 3D training: computing them at every step and
at every evaluation repeats work. :class:`FrameFeatureCache` computes them once per frame and keeps them:

* **Key.** A frame is found by the SHA-256 of its colour image's bytes, under a folder named by the
  SHA-256 of the encoder's weights (every parameter and buffer, names, dtypes and shapes included):
  ``<root>/<encoder digest>/<frame digest>.npy``. Retraining the encoder changes the digest, so its
  features are never mixed with another encoder's; a changed frame changes its own digest. Old folders
  are left in place (delete ``root`` to reclaim the space).
* **One rule for every path.** :func:`frame_features` is what the detectors use with or without a
  cache: each frame through the encoder alone (batch 1, so its result does not depend on which frames
  happen to share a batch), rounded to float16 (the stored precision: a relative error below 2^-11), and
  returned as float32. Cached and freshly computed features are therefore bit-identical, and a run does
  not depend on what the cache held when it started.
* **Files** are written atomically (:func:`priors3d.io.atomic_write_bytes`), so processes that share a
  cache (two trainings side by side, torchrun ranks) never read a half-written file; they may compute the
  same frame twice, and write the same bytes.

Size: a 192 x 144 frame of the compact preset gives 64 x 18 x 24 float16 features, 55 KB; the compact
dataset's 8,000 frames take about 440 MB.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..io import atomic_write_bytes

__all__ = ["STORED_DTYPE", "default_feature_dir", "encoder_digest", "frame_features", "encoder_features",
           "FrameFeatureCache"]

#: Precision of the kept features.
STORED_DTYPE = torch.float16


def default_feature_dir() -> Path:
    """``$PRIORS3D_FEATURE_DIR`` if set, else ``~/.cache/priors3d/features``."""
    env = os.environ.get("PRIORS3D_FEATURE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "priors3d" / "features"


def encoder_digest(encoder: nn.Module) -> str:
    """Hex SHA-256 of the encoder's state (each entry's name, dtype, shape and bytes, in order)."""
    h = hashlib.sha256()
    for name, value in encoder.state_dict().items():
        h.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def frame_features(encoder: nn.Module, color: torch.Tensor) -> torch.Tensor:
    """(V, C, h, w) float32 features of (V, H, W, 3) uint8 frames: ``encoder.features(encoder.normalize(.))``
    one frame at a time, rounded to :data:`STORED_DTYPE` (the rule every path follows, see the module)."""
    if len(color) == 0:
        raise ValueError("color holds no frame; expected (V, H, W, 3) uint8 with V >= 1")
    return torch.cat([encoder.features(encoder.normalize(color[v:v + 1])).to(STORED_DTYPE).float()
                      for v in range(len(color))])


class FrameFeatureCache:
    """Per-frame features of frozen encoders, in memory and in ``root`` (see the module docstring).

    Args:
        root: the cache folder (default :func:`default_feature_dir`), created when first written.
        keep_in_memory: also keep every frame's features in this process (float16) after first use.

    ``hits`` / ``misses`` count the frames found (in memory or on disk) and computed.
    """

    def __init__(self, root=None, keep_in_memory: bool = True):
        self.root = Path(root).expanduser() if root is not None else default_feature_dir()
        self.keep_in_memory = bool(keep_in_memory)
        self.hits = 0
        self.misses = 0
        self._memory: dict[tuple[str, str], torch.Tensor] = {}
        self._encoders: dict[int, tuple[nn.Module, str]] = {}

    def _encoder_key(self, encoder: nn.Module) -> str:
        # Frozen encoders do not change, so each one is hashed once (kept with the object, so its id stays valid).
        found = self._encoders.get(id(encoder))
        if found is None or found[0] is not encoder:
            found = (encoder, encoder_digest(encoder)[:16])
            self._encoders[id(encoder)] = found
        return found[1]

    def features(self, encoder: nn.Module, color: torch.Tensor) -> torch.Tensor:
        """(V, C, h, w) float32 features of (V, H, W, 3) uint8 frames on ``color``'s device, equal to
        :func:`frame_features` (kept ones read back, the others computed and kept)."""
        if len(color) == 0:
            raise ValueError("color holds no frame; expected (V, H, W, 3) uint8 with V >= 1")
        folder = self.root / self._encoder_key(encoder)
        rows = [self._frame(encoder, folder, hashlib.sha256(color[v].cpu().contiguous().numpy().tobytes()).hexdigest(),
                            color[v:v + 1]) for v in range(len(color))]
        return torch.cat(rows).to(color.device).float()

    def _frame(self, encoder, folder: Path, key: str, color: torch.Tensor) -> torch.Tensor:
        memo = (folder.name, key)
        if memo in self._memory:
            self.hits += 1
            return self._memory[memo]
        path = folder / f"{key}.npy"
        try:
            feats = torch.from_numpy(np.load(path, allow_pickle=False))
            self.hits += 1
        except (OSError, ValueError):  # absent, or unreadable: compute it (again)
            feats = frame_features(encoder, color).to(STORED_DTYPE).cpu()
            buffer = io.BytesIO()
            np.save(buffer, feats.numpy(), allow_pickle=False)
            atomic_write_bytes(path, buffer.getvalue())
            self.misses += 1
        if self.keep_in_memory:
            self._memory[memo] = feats
        return feats


def encoder_features(encoder: nn.Module, color: torch.Tensor, cache: FrameFeatureCache | None = None) -> torch.Tensor:
    """:func:`frame_features` of the frames, read from and kept in ``cache`` when one is given (the same values)."""
    return frame_features(encoder, color) if cache is None else cache.features(encoder, color)
