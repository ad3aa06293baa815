"""2D pre-training of the colour encoder on semantic segmentation (Section 3.5.1).

3D-SIS back-projects the features of a 2D network that was first trained on 2D semantic segmentation
and is then frozen (Section 3.5.1; the public code freezes it too). :func:`train_enet` does that
pre-training on a dataset folder made by ``python -m priors3d make-data``:

* **Data.** Every frame of every training scan with its label image from
  :func:`~priors3d.data.prepare.frame_semantic_labels` (the scan's 3D labels projected through the depth
  map), both cached in memory as uint8.
* **Batches.** Step ``t`` of a run with seed ``s`` uses batch ``t mod E`` of epoch ``t div E`` (E = frames //
  batch size) of the permutation drawn from ``numpy.random.default_rng([s, epoch])``, and flips each
  image (and its labels) horizontally with probability 1/2 drawn from ``default_rng([s, t])``. The data
  order therefore depends only on ``(seed, step)``. Under torchrun, ``batch_size`` is per rank: the
  step's batch of ``W * batch_size`` frames is drawn as above and rank ``r`` takes its ``r``-th slice.
* **Loss.** Per-pixel cross entropy over the K = 11 classes with void (0) ignored. ENet's class weights
  ``1 / ln(1.02 + p_c)`` (``p_c`` = the class's share of the labelled training pixels; ``weighted=True``)
  are available, but on the compact budget they cost mIoU (measured below), so the default is unweighted.
* **Optimiser.** Adam with a linear warm-up over the first 5% of the steps, then a cosine decay to zero
  (:class:`priors3d.train.loop.WarmupCosine`); weight decay 1e-4 on the convolution kernels only (not on
  BatchNorm and PReLU parameters). SGD with Nesterov momentum 0.9 did worse (measured below).
* **Checkpoints.** ``out_dir/enet.pt`` (kind ``"enet"``, written by :func:`priors3d.train.loop.run_training`)
  every ``checkpoint_every`` steps and at the end. ``resume=True`` continues from it: model, optimiser
  and the torch random state (dropout) are restored, and since the data order depends only on
  ``(seed, step)`` the resumed run ends with exactly the parameters of an uninterrupted one. The run's
  configuration (including ``steps``, which shapes the learning-rate schedule) must match the
  checkpoint's; to train longer, start a new run.
* **Evaluation.** 2D mIoU over the 10 classes (wall, floor, 8 things) and pixel accuracy on the
  validation split, counted over all its labelled pixels (:mod:`priors3d.eval.semantic`), written
  atomically to ``out_dir/enet_metrics.json``.

Measured on the compact preset (160 training scans x 40 frames of 192 x 144 = 6400 frames; 20 validation
scans = 800 frames), seed 0, on a 2-core CPU with nothing else running, val mIoU over the 10 classes:

=====================================================  =======  ===========
run                                                    mIoU     pixel acc.
=====================================================  =======  ===========
default: Adam lr 5e-3, unweighted, 500 steps           0.640    0.833
Adam lr 1e-2, unweighted, 500 steps                    0.631    0.824
Adam lr 5e-3, ENet class weights, 500 steps            0.592    0.788
Adam lr 1e-2, ENet class weights, 500 steps            0.600    0.785
SGD (Nesterov 0.9) lr 0.05, ENet class weights, 500    0.562    0.759
Adam lr 5e-3, unweighted, 600 steps                    0.648    0.833
Adam lr 1e-2, unweighted, 600 steps                    0.653    0.838
=====================================================  =======  ===========

Gaps of about 0.01 between the unweighted Adam runs are small (the spread over seeds was not measured);
the class weights cost 4-5 points and SGD 8. Per class (default run): wall 0.83, floor 0.76, display 0.46, table 0.63, bathtub 0.59,
trashbin 0.83, sofa 0.67, chair 0.38, cabinet 0.35, bookshelf 0.90. A 500-step run takes about 145 s:
~32 s to load the 160 scans and build their labels, ~105 s of training (0.21 s per step of 16 images),
~7 s to evaluate. (On a loaded machine, with other processes competing for the two cores, the same run
took several times as long.)
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..classes import CLASSES
from ..data.datasets import split_paths
from ..data.prepare import frame_semantic_labels
from ..data.scan import load_scan
from ..eval.semantic import confusion_matrix, pixel_accuracy, semantic_iou
from ..io import write_json
from ..nn.enet import ENetEncoder
from ..validation import check_int
from .checkpoint import CheckpointError, load_checkpoint
from .distributed import ranks
from .loop import Stage, WarmupCosine, check_checkpoint_free, run_training

__all__ = ["DEFAULT_STEPS", "DEFAULT_LR", "CHECKPOINT_NAME", "METRICS_NAME", "load_frames", "class_weights",
           "train_enet", "evaluate_enet", "load_enet", "encoder_for"]

#: Steps of the default run. On the compact preset at batch 16 this is about 1.5 epochs of the 6400
#: training frames and, with loading and evaluation, fits the ~3 minute budget on a 2-core CPU.
DEFAULT_STEPS = 500
DEFAULT_LR = 5e-3
CHECKPOINT_NAME = "enet.pt"
CHECKPOINT_KIND = "enet"
METRICS_NAME = "enet_metrics.json"
WEIGHT_DECAY = 1e-4
WARMUP_FRACTION = 0.05
#: The 10 evaluated classes: every class except void.
EVAL_CLASS_IDS = tuple(c.id for c in CLASSES if c.id != 0)


def load_frames(data_dir, split: str, progress: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every frame of a split with its 2D labels, for 2D training and evaluation.

    Args:
        data_dir: a dataset folder made by ``python -m priors3d make-data`` (``dataset.json`` inside).
        split: "train", "val" or "test".
        progress: show a tqdm bar over the scans.
    Returns:
        colour (F, H, W, 3) uint8, labels (F, H, W) uint8 (:func:`frame_semantic_labels`), and the
        names of the scans they come from; F = the split's total number of frames.
    """
    paths = split_paths(data_dir, split)
    colors, labels, names = [], [], []
    for path in tqdm(paths, desc=f"2D labels ({split})", unit="scan", disable=not progress):
        scan = load_scan(path)
        if colors and scan.color.shape[1:] != colors[0].shape[1:]:
            raise ValueError(f"{path}: frames of {scan.color.shape[2]} x {scan.color.shape[1]} pixels, but the "
                             f"split's first scan has {colors[0].shape[2]} x {colors[0].shape[1]}")
        colors.append(scan.color)
        labels.append(frame_semantic_labels(scan))
        names.append(scan.name)
    if not colors:
        return np.zeros((0, 0, 0, 3), np.uint8), np.zeros((0, 0, 0), np.uint8), []
    return np.concatenate(colors), np.concatenate(labels), names


def class_weights(labels: np.ndarray, num_classes: int) -> torch.Tensor:
    """ENet's class weighting ``w_c = 1 / ln(1.02 + p_c)``, ``p_c`` = class c's share of labelled pixels.

    Args:
        labels: (...) uint8 label images (0 = void, not counted); num_classes: K.
    Returns:
        (K,) float32 weights; void (class 0) gets 0 (it is ignored anyway). Absent classes get the
        largest weight, 1 / ln(1.02) ~ 50.5.
    """
    counts = np.bincount(np.asarray(labels).ravel(), minlength=num_classes)[:num_classes].astype(np.float64)
    counts[0] = 0
    share = counts / max(counts.sum(), 1.0)
    weights = 1.0 / np.log(1.02 + share)
    weights[0] = 0.0
    return torch.tensor(weights, dtype=torch.float32)


def _batch(step: int, seed: int, num_frames: int, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices and horizontal-flip flags of step ``step`` (depend only on seed and step)."""
    per_epoch = max(num_frames // batch_size, 1)
    epoch, index = divmod(step, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(num_frames)
    frames = order[index * batch_size:(index + 1) * batch_size]
    flips = np.random.default_rng([seed, step]).random(len(frames)) < 0.5
    return frames, flips


def _optimizer(model: ENetEncoder, lr: float) -> torch.optim.Optimizer:
    decay = [p for p in model.parameters() if p.ndim > 1]  # convolution kernels
    rest = [p for p in model.parameters() if p.ndim <= 1]  # BatchNorm, PReLU, biases
    return torch.optim.Adam([{"params": decay, "weight_decay": WEIGHT_DECAY}, {"params": rest, "weight_decay": 0.0}],
                            lr=lr)


def _loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    if not (labels > 0).any():  # an all-void batch: no signal (cross entropy would give NaN)
        return logits.sum() * 0.0
    return F.cross_entropy(logits, labels, weight=weights, ignore_index=0)


@torch.no_grad()
def evaluate_enet(model: ENetEncoder, color: np.ndarray, labels: np.ndarray, batch_size: int = 40) -> dict:
    """2D segmentation quality of ``model`` on frames with labels (eval mode, no gradients).

    Args:
        model: an :class:`ENetEncoder`; color: (F, H, W, 3) uint8; labels: (F, H, W) uint8 (0 = void,
            not counted); batch_size: frames per forward pass.
    Returns:
        ``{"miou": float, "pixel_accuracy": float, "iou": {class name: IoU or None}, "frames": F,
        "pixels": labelled pixels}``; the mIoU is the mean over the 10 non-void classes present in
        ground truth or prediction, IoUs of absent classes are None (NaN in the maths); miou and
        pixel_accuracy are None when there is no labelled pixel (e.g. F = 0).
    """
    color, labels = np.asarray(color), np.asarray(labels)
    if color.dtype != np.uint8 or color.ndim != 4 or color.shape[-1] != 3:
        raise ValueError(f"color must be (F, H, W, 3) uint8, got {color.shape} {color.dtype}")
    if labels.dtype != np.uint8 or labels.shape != color.shape[:3]:
        raise ValueError(f"labels must be (F, H, W) = {color.shape[:3]} uint8, got {labels.shape} {labels.dtype}")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    conf = np.zeros((model.num_classes, model.num_classes), np.int64)
    for start in range(0, len(color), batch_size):
        pred = model.predict(model.normalize(color[start:start + batch_size]))
        gt = torch.from_numpy(labels[start:start + batch_size]).to(device)
        conf += confusion_matrix(pred, gt, model.num_classes, ignore_index=0)
    model.train(was_training)
    iou = semantic_iou(conf)
    chosen = iou[list(EVAL_CLASS_IDS)]
    return {
        "miou": float(np.nanmean(chosen)) if np.isfinite(chosen).any() else None,
        "pixel_accuracy": None if conf.sum() == 0 else pixel_accuracy(conf),
        "iou": {CLASSES[c].name: (None if math.isnan(iou[c]) else float(iou[c])) for c in EVAL_CLASS_IDS},
        "frames": int(len(color)),
        "pixels": int(conf.sum()),
    }


def train_enet(data_dir, out_dir, *, steps: int = DEFAULT_STEPS, batch_size: int = 16, lr: float = DEFAULT_LR,
               seed: int = 0, resume: bool = False, progress: bool = True, device="cpu",
               checkpoint_every: int = 100, weighted: bool = False, overwrite: bool = False) -> dict:
    """Pre-train the 2D encoder on the frames of a dataset's train split and evaluate it on val (Section 3.5.1).

    See the module docstring for data, batches, loss, optimiser, checkpoints and the resume rule.

    Args:
        data_dir: dataset folder from ``python -m priors3d make-data``.
        out_dir: where ``enet.pt`` and ``enet_metrics.json`` go (created).
        steps: optimisation steps (>= 1). batch_size: frames per step (>= 1). lr: Adam's peak rate (> 0).
        seed: seeds the initial weights, the data order, the flips and dropout.
        resume: continue from ``out_dir/enet.pt`` when it exists (else start afresh).
        overwrite: without ``resume``, replace an existing ``enet.pt`` (otherwise refused:
            :class:`~priors3d.train.loop.CheckpointExistsError`).
        progress: tqdm bars with the running loss.
        device: torch device for training and evaluation.
        checkpoint_every: steps between checkpoints (>= 1); one is always written at the end.
        weighted: ENet's class weights in the loss (:func:`class_weights`); False = plain cross entropy.
    Returns:
        the metrics dict written to ``enet_metrics.json``: :func:`evaluate_enet`'s keys for the val split
        (``miou``, ``pixel_accuracy``, ``iou``, ``frames``, ``pixels``; None when the split is empty), plus
        ``split``, ``val_scans``, ``steps``, ``resumed_from``, ``train_frames``, ``final_loss``,
        ``seconds`` {"data", "train", "eval", "total"} (data = loading the train split and building its
        labels; eval includes loading the val split), ``checkpoint`` and ``config``.
    Raises:
        ValueError for bad arguments or data; :class:`CheckpointError` when resuming from a checkpoint of
        another configuration.
    """
    clock = time.perf_counter()
    steps = check_int("steps", steps, 1)
    batch_size = check_int("batch_size", batch_size, 1)
    seed = check_int("seed", seed, 0)
    checkpoint_every = check_int("checkpoint_every", checkpoint_every, 1)
    if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr={lr!r} must be a positive number")
    device = torch.device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / CHECKPOINT_NAME
    check_checkpoint_free(path, resume, overwrite)  # before loading the frames

    color, labels, train_names = load_frames(data_dir, "train", progress)
    if len(color) == 0:
        raise ValueError(f"data_dir={str(data_dir)!r}: the train split holds no frames")
    torch.manual_seed(seed)
    model = ENetEncoder().to(device)
    weights = (class_weights(labels, model.num_classes) if weighted
               else torch.ones(model.num_classes)).to(device)
    optimizer = _optimizer(model, float(lr))
    schedule = WarmupCosine(float(lr), steps, WARMUP_FRACTION)
    config = {"model": model.config(), "steps": steps, "batch_size": batch_size, "lr": float(lr),
              "seed": seed, "weighted": bool(weighted), "optimizer": "adam", "weight_decay": WEIGHT_DECAY,
              **schedule.to_dict(), "train_scans": train_names}
    data_seconds = time.perf_counter() - clock
    where = ranks()

    def batch(step: int):
        frames, flips = _batch(step, seed, len(color), batch_size * where.world_size)  # the step's frames, all ranks
        mine = slice(where.rank * batch_size, (where.rank + 1) * batch_size)
        frames, flips = frames[mine], flips[mine]
        images = model.normalize(color[frames])
        target = torch.from_numpy(labels[frames]).to(device).long()
        flip = torch.from_numpy(flips).to(device)
        return (torch.where(flip[:, None, None, None], images.flip(-1), images),
                torch.where(flip[:, None, None], target.flip(-1), target))

    def loss(batch, stage: str, step: int) -> dict:
        images, target = batch
        return {"loss": _loss(model(images)[1], target, weights)}

    clock = time.perf_counter()
    run = run_training(model, optimizer, stages=[Stage("train", steps)], loss_fn=loss, batch_fn=batch,
                       lr_at=schedule, kind=CHECKPOINT_KIND, config=config, checkpoint=path,
                       checkpoint_every=checkpoint_every, resume=resume, overwrite=overwrite, progress=progress,
                       desc="train ENet (2D)", mixed_precision=True)
    start, log = run.resumed_from, run.log
    train_seconds = time.perf_counter() - clock
    train_frames = len(color)
    del color, labels

    clock = time.perf_counter()
    val_color, val_labels, val_names = load_frames(data_dir, "val", progress)
    metrics = evaluate_enet(model, val_color, val_labels)
    eval_seconds = time.perf_counter() - clock
    result = {
        **metrics, "split": "val", "val_scans": len(val_names), "steps": steps, "resumed_from": start,
        "train_frames": train_frames, "final_loss": round(log[-1]["loss"], 5) if log else None,
        "seconds": {"data": round(data_seconds, 2), "train": round(train_seconds, 2), "eval": round(eval_seconds, 2),
                    "total": round(data_seconds + train_seconds + eval_seconds, 2)},
        "checkpoint": str(path), "config": {k: v for k, v in config.items() if k != "train_scans"},
    }
    if where.is_main:
        write_json(out / METRICS_NAME, result)
    return result


def load_enet(path, device="cpu") -> ENetEncoder:
    """The trained encoder of a :func:`train_enet` checkpoint, in eval mode, on ``device``.

    Args:
        path: ``enet.pt`` written by :func:`train_enet`; device: torch device.
    Returns:
        an :class:`ENetEncoder` built from the checkpoint's model configuration, with its weights.
    Raises:
        :class:`CheckpointError` when the file is missing or damaged, is not an ENet checkpoint, or its
        weights do not fit the configuration it names.
    """
    if not Path(path).exists():
        raise CheckpointError(f"{Path(path).name}: checkpoint not found (no trained 2D encoder at {path}); train it "
                              f"with `python -m priors3d train enet --data-dir DATA --out {Path(path).parent}`")
    state = load_checkpoint(path, map_location=device, kind=CHECKPOINT_KIND)
    config = state["config"]
    if not isinstance(config.get("model"), dict):
        raise CheckpointError(f"{Path(path).name}: its configuration holds no model settings; train one with "
                              f"`python -m priors3d train enet`")
    try:
        model = ENetEncoder(**config["model"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{Path(path).name}: its model configuration {config['model']} is not valid "
                              f"for ENetEncoder ({exc})") from None
    load_checkpoint(path, model=model, map_location=device)
    return model.to(device).eval()


def encoder_for(config, enet_path, device="cpu") -> ENetEncoder | None:
    """The trained 2D encoder a detector's config needs: None when ``config.use_color`` is False, else
    :func:`load_enet` of ``enet_path``, whose feature channels must equal ``config.color_channels``."""
    if not config.use_color:
        return None
    if enet_path is None:
        raise ValueError("this configuration uses colour: pass enet_path (train it with "
                         "`python -m priors3d train enet`)")
    encoder = load_enet(enet_path, device=device)
    if encoder.feature_channels != config.color_channels:
        raise ValueError(f"the encoder at {enet_path} gives {encoder.feature_channels} feature channels; "
                         f"the configuration expects color_channels={config.color_channels}")
    return encoder
