"""The ScanNet 3D semantic instance benchmark's file format: write, read and evaluate folders of it.

Predictions (one folder, ``pred_dir``):

- ``<pred_dir>/<scene>.txt``: one line per predicted instance,
  ``<relative mask path> <label id> <confidence>`` separated by whitespace, e.g.
  ``predicted_masks/scene0000_00_000.txt 5 0.93``. The path is relative to the ``.txt`` file's folder
  and must stay inside ``pred_dir``.
- each mask file: one integer per element (mesh vertex for ScanNet, voxel here), in the scene's element
  order; non-zero means inside.

Ground truth (one folder, ``gt_dir``): ``<gt_dir>/<scene>.txt`` with one integer per element,
``label_id * 1000 + instance_id`` (instance ids 1-based, unique within the scene; 0 = unannotated).
The label is ``id // 1000``; elements whose label is not an evaluated class are *void* for the ignore
rule (see :mod:`priors3d.eval.instances`).

Every problem with a file raises :class:`BenchmarkFileError` (a ``ValueError``) naming the file, the
line and what was expected: among them binary (non-text) files, and GT files that hold raw label or
instance ids instead of ``label_id * 1000 + instance_id``. All writes are atomic (:mod:`priors3d.io`).

Which scenes are evaluated follows the official script: every prediction file in ``pred_dir`` needs
its GT file, and GT scenes without a prediction file are not evaluated; :func:`evaluate_folders` warns
with one line naming them (:class:`MissingPredictionsWarning`) and can count their instances as missed.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes, atomic_write_text
from .instances import APTable, Instances, evaluate_instances

__all__ = [
    "BenchmarkFileError",
    "MissingPredictionsWarning",
    "MASK_FOLDER",
    "write_predictions",
    "read_predictions",
    "ground_truth_ids",
    "write_ground_truth",
    "read_ground_truth",
    "evaluate_folders",
]

#: Sub-folder of ``pred_dir`` that :func:`write_predictions` puts the mask files in.
MASK_FOLDER = "predicted_masks"
# Results files that may sit next to the prediction files (the official script's default output).
_RESULT_FILES = frozenset({"semantic_instance_evaluation.txt"})


class BenchmarkFileError(ValueError):
    """A benchmark file is missing or malformed; the message names the file and line."""


class MissingPredictionsWarning(UserWarning):
    """GT scenes without a prediction file (one line naming them)."""


def _check_scene(scene: str) -> str:
    if not isinstance(scene, str) or not scene or scene in (".", "..") or any(c in scene for c in "/\\ \t\n"):
        raise ValueError(f"scene={scene!r} must be a non-empty file name without spaces or path separators")
    return scene


def _decode_text(path: Path, data: bytes, expected: str) -> str:
    """``data`` (the bytes of ``path``) as text; BenchmarkFileError naming the file if it is binary."""
    nul = data.find(b"\0")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        nul = exc.start if nul < 0 else min(nul, exc.start)
    if nul >= 0:
        raise BenchmarkFileError(f"{path}: not a text file (byte {data[nul]:#04x} at offset {nul} is not text); "
                                 f"expected {expected}") from None
    return text


def _read_ints(path: Path) -> np.ndarray:
    """(N,) int64 from a file with one integer per line."""
    if not path.is_file():
        raise BenchmarkFileError(f"{path}: file not found")
    data = path.read_bytes()
    raw = np.frombuffer(data, dtype=np.uint8)
    digits = raw[0::2] - ord("0")
    if raw.size % 2 == 0 and np.all(raw[1::2] == ord("\n")) and np.all(digits <= 9):  # one digit per line
        return digits.astype(np.int64)
    lines = _decode_text(path, data, "one integer per line").splitlines()
    try:
        return np.array(lines, dtype=np.int64)
    except (ValueError, OverflowError):
        for lineno, text in enumerate(lines, 1):
            try:
                int(text)
            except ValueError:
                raise BenchmarkFileError(f"{path}, line {lineno}: {text!r} is not an integer "
                                         "(expected one integer per line)") from None
        raise BenchmarkFileError(f"{path}: a value does not fit in int64") from None


def _ints_to_bytes(values: np.ndarray) -> bytes:
    return ("\n".join(map(str, values.tolist())) + "\n").encode("ascii")


def write_predictions(pred_dir, scene: str, instances: Instances, label_ids=None) -> Path:
    """Write one scan's predicted instances in the benchmark format.

    Args:
        pred_dir: the prediction folder (created if missing).
        scene: scene name, the file stem (``<pred_dir>/<scene>.txt``).
        instances: predictions with ``scores``; masks (K, V).
        label_ids: optional (K,) int label ids to write instead of ``instances.classes`` (e.g. NYU40
            ids for the official benchmark).
    Returns:
        the path of ``<scene>.txt``. Mask k goes to ``predicted_masks/<scene>_<k:03d>.txt``; the masks
        are written first, the index file last.
    """
    scene = _check_scene(scene)
    if not isinstance(instances, Instances) or instances.scores is None:
        raise ValueError("instances must be Instances with scores (predictions need confidences)")
    labels = instances.classes if label_ids is None else np.asarray(label_ids)
    if labels.shape != (len(instances),) or not np.issubdtype(labels.dtype, np.integer) or np.any(labels < 0):
        raise ValueError(f"label_ids must be ({len(instances)},) non-negative integers, got shape {labels.shape} "
                         f"dtype {labels.dtype}")
    pred_dir = Path(pred_dir)
    newline = np.full(instances.num_elements, ord("\n"), dtype=np.uint8)
    lines = []
    for k, (mask, label, score) in enumerate(zip(instances.masks, labels.tolist(), instances.scores.tolist())):
        rel = f"{MASK_FOLDER}/{scene}_{k:03d}.txt"
        digits = np.where(mask, ord("1"), ord("0")).astype(np.uint8)
        atomic_write_bytes(pred_dir / rel, np.stack([digits, newline], axis=1).tobytes())
        lines.append(f"{rel} {int(label)} {score!r}\n")
    return atomic_write_text(pred_dir / f"{scene}.txt", "".join(lines))


def _mask_path(pred_dir: Path, listing: Path, lineno: int, rel: str) -> Path:
    where = f"{listing}, line {lineno}"
    if Path(rel).is_absolute():
        raise BenchmarkFileError(f"{where}: mask path {rel!r} is absolute; expected a path relative to {listing.parent}")
    if ".." in Path(rel).parts:
        raise BenchmarkFileError(f"{where}: mask path {rel!r} contains '..'; mask files must stay inside {pred_dir}")
    path = (listing.parent / rel).resolve()
    if not path.is_relative_to(pred_dir.resolve()):
        raise BenchmarkFileError(f"{where}: mask path {rel!r} resolves to {path}, outside {pred_dir}")
    return path


def read_predictions(pred_dir, scene: str, num_elements: int | None = None) -> Instances:
    """Read one scan's predictions written in the benchmark format.

    Args:
        pred_dir: the prediction folder; scene: the scene name (reads ``<pred_dir>/<scene>.txt``).
        num_elements: expected mask length V (the GT's element count); None: all masks must agree.
    Returns:
        :class:`Instances` with classes (K,) = the label ids, masks (K, V) bool (mask values != 0),
        scores (K,), boxes None. A prediction file without lines gives K = 0 (V = num_elements or 0).
    Raises:
        BenchmarkFileError for a missing or binary (non-text) file, a line without exactly three fields,
        a non-numeric or negative label, a non-numeric or non-finite confidence, a mask path that is
        absolute, holds ``..``, leaves ``pred_dir`` or repeats, a binary mask file, a mask value that is
        not an integer, or a mask whose length differs from ``num_elements`` (or from the other masks).
    """
    pred_dir = Path(pred_dir)
    listing = pred_dir / f"{_check_scene(scene)}.txt"
    if not listing.is_file():
        raise BenchmarkFileError(f"{listing}: prediction file not found")
    classes, scores, masks, seen = [], [], [], {}
    content = _decode_text(listing, listing.read_bytes(), "lines '<mask path> <label id> <confidence>'")
    for lineno, text in enumerate(content.splitlines(), 1):
        if not text.strip():
            continue
        where = f"{listing}, line {lineno}"
        fields = text.split()
        if len(fields) != 3:
            raise BenchmarkFileError(f"{where}: expected 3 fields '<mask path> <label id> <confidence>', "
                                     f"got {len(fields)}: {text!r}")
        rel, label_text, conf_text = fields
        try:
            label = float(label_text)
            confidence = float(conf_text)
        except ValueError:
            raise BenchmarkFileError(f"{where}: label id {label_text!r} and confidence {conf_text!r} must be "
                                     "numbers") from None
        if not (np.isfinite(label) and label == int(label) and label >= 0):
            raise BenchmarkFileError(f"{where}: label id {label_text!r} must be a non-negative integer")
        if not np.isfinite(confidence):
            raise BenchmarkFileError(f"{where}: confidence {conf_text!r} must be finite")
        path = _mask_path(pred_dir, listing, lineno, rel)
        if path in seen:
            raise BenchmarkFileError(f"{where}: mask path {rel!r} already used on line {seen[path]}")
        seen[path] = lineno
        if not path.is_file():
            raise BenchmarkFileError(f"{where}: mask file {path} not found")
        mask = _read_ints(path) != 0
        expected = num_elements if num_elements is not None else (len(masks[0]) if masks else len(mask))
        if len(mask) != expected:
            source = "the ground truth" if num_elements is not None else "the first mask of this file"
            raise BenchmarkFileError(f"{where}: mask file {path} has {len(mask)} values; expected {expected} "
                                     f"(one per element, as {source})")
        classes.append(int(label))
        scores.append(confidence)
        masks.append(mask)
    width = num_elements if num_elements is not None else (len(masks[0]) if masks else 0)
    stacked = np.stack(masks) if masks else np.zeros((0, width), dtype=bool)
    return Instances(np.array(classes, dtype=np.int64), stacked, None, np.array(scores, dtype=np.float64))


def ground_truth_ids(instances: Instances) -> np.ndarray:
    """(V,) int64 benchmark GT ids of one scan: ``class * 1000 + (k + 1)`` on the elements of instance
    row k, 0 elsewhere. Instances must not overlap, their classes must be >= 1 and there must be at most
    999 of them (the encoding's limits)."""
    if not isinstance(instances, Instances):
        raise ValueError(f"instances must be Instances, got {type(instances).__name__}")
    if len(instances) > 999:
        raise ValueError(f"instances holds {len(instances)} instances; the benchmark encoding allows at most 999")
    if np.any(instances.classes < 1):
        raise ValueError(f"instance classes must be >= 1 (0 is void), got {sorted(set(instances.classes.tolist()))}")
    count = instances.masks.sum(axis=0)
    if np.any(count > 1):
        raise ValueError(f"GT instances overlap on {int((count > 1).sum())} elements (first at element "
                         f"{int(np.flatnonzero(count > 1)[0])}); each element can belong to one instance only")
    codes = np.concatenate([[0], instances.classes * 1000 + np.arange(1, len(instances) + 1)])
    owner = np.vstack([count == 0, instances.masks]).argmax(axis=0)  # row 0 stands for "no instance"
    return codes[owner].astype(np.int64)


def write_ground_truth(gt_dir, scene: str, ids) -> Path:
    """Write ``<gt_dir>/<scene>.txt``: the (V,) non-negative integer ids (``label * 1000 + instance``,
    see :func:`ground_truth_ids`), one per line. Returns the path."""
    ids = np.asarray(ids)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer) or np.any(ids < 0):
        raise ValueError(f"ids must be a non-empty (V,) array of non-negative integers, got shape {ids.shape} "
                         f"dtype {ids.dtype}")
    return atomic_write_bytes(Path(gt_dir) / f"{_check_scene(scene)}.txt", _ints_to_bytes(ids))


def read_ground_truth(gt_dir, scene: str, class_ids: Sequence[int]) -> tuple[Instances, np.ndarray]:
    """Read ``<gt_dir>/<scene>.txt`` into GT instances and the void mask.

    Args:
        gt_dir: the GT folder; scene: the scene name.
        class_ids: the evaluated label ids.
    Returns:
        (instances, void): every distinct non-zero id whose label ``id // 1000`` is in ``class_ids`` is an
        instance (rows in ascending id order, the order the official script walks them; boxes and scores
        None); void is (V,) bool, True where the label is not an evaluated class (unannotated elements
        included), as the script's void mask.
    Raises:
        BenchmarkFileError for a missing, binary or empty file, a value that is not an integer or is
        negative, and a file whose non-zero values are all below 1000: raw label (or instance) ids
        instead of ``label * 1000 + instance``, which would leave every class without GT.
    """
    path = Path(gt_dir) / f"{_check_scene(scene)}.txt"
    ids = _read_ints(path)
    if ids.size == 0:
        raise BenchmarkFileError(f"{path}: empty; expected one id per element")
    if np.any(ids < 0):
        line = int(np.flatnonzero(ids < 0)[0]) + 1
        raise BenchmarkFileError(f"{path}, line {line}: id {ids[line - 1]} is negative; expected label * 1000 + instance")
    if ids.max() < 1000 and ids.max() > 0:
        seen = np.unique(ids[ids != 0])
        shown = ", ".join(map(str, seen[:10].tolist())) + (f", ... ({len(seen)} distinct)" if len(seen) > 10 else "")
        raise BenchmarkFileError(f"{path}: every non-zero value is below 1000 (values seen: {shown}); expected "
                                 "label_id * 1000 + instance_id per element (e.g. 5001 for instance 1 of label 5, "
                                 "0 = unannotated): are these raw label or instance ids? Write GT with "
                                 "ground_truth_ids() and write_ground_truth()")
    labels = ids // 1000
    evaluated = np.isin(labels, np.asarray(list(class_ids), dtype=np.int64))
    codes = np.unique(ids[evaluated & (ids != 0)])
    instances = Instances(codes // 1000, ids[None, :] == codes[:, None])
    return instances, ~evaluated


def evaluate_folders(pred_dir, gt_dir, class_ids: Sequence[int], iou_thresholds: Sequence[float] = (0.25, 0.5),
                     min_region_size: int = 1, class_names: Sequence[str] | None = None,
                     missing: str = "skip") -> APTable:
    """Evaluate a prediction folder against a GT folder, as the benchmark script does (mask AP).

    Every ``*.txt`` in the root of ``pred_dir`` (except the official results file
    ``semantic_instance_evaluation.txt``) is one scene and needs ``<gt_dir>/<same name>``, as in the
    official script. See :func:`priors3d.eval.instances.evaluate_instances` for the other arguments and
    the result.

    Args:
        missing: what to do with GT scenes (``<gt_dir>/*.txt``) that have no prediction file. "skip":
            they are not evaluated, as the official script (which lists the prediction folder) does;
            "count": their GT instances count as missed, as if their prediction files were empty. Both
            warn once (:class:`MissingPredictionsWarning`, one line naming the scenes).
    """
    if missing not in ("skip", "count"):
        raise ValueError(f"missing={missing!r}; expected 'skip' (the official script's behaviour) or 'count'")
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    for name, folder in (("pred_dir", pred_dir), ("gt_dir", gt_dir)):
        if not folder.is_dir():
            raise BenchmarkFileError(f"{name}={folder} is not a folder")
    listings = sorted(p for p in pred_dir.glob("*.txt") if p.is_file() and p.name not in _RESULT_FILES)
    if not listings:
        raise BenchmarkFileError(f"{pred_dir} holds no prediction files (<scene>.txt)")
    predicted = {p.name for p in listings}
    unpredicted = sorted(p.stem for p in gt_dir.glob("*.txt")
                         if p.is_file() and p.name not in predicted and p.name not in _RESULT_FILES)
    if unpredicted:
        shown = ", ".join(unpredicted[:10]) + (f", ... ({len(unpredicted)} in all)" if len(unpredicted) > 10 else "")
        effect = ("not evaluated (as in the official script; evaluate_folders(..., missing='count') counts "
                  "them as missed)" if missing == "skip" else "counted as missed (missing='count')")
        warnings.warn(f"{len(unpredicted)} GT scene(s) in {gt_dir} have no prediction file in {pred_dir}: {shown}; "
                      f"their instances are {effect}", MissingPredictionsWarning, stacklevel=2)
    preds, gts, voids = [], [], []
    for listing in listings:
        if not (gt_dir / listing.name).is_file():
            raise BenchmarkFileError(f"{gt_dir / listing.name}: no ground truth file for prediction file {listing}")
        gt, void = read_ground_truth(gt_dir, listing.stem, class_ids)
        preds.append(read_predictions(pred_dir, listing.stem, num_elements=len(void)))
        gts.append(gt)
        voids.append(void)
    if missing == "count":
        for scene in unpredicted:
            gt, void = read_ground_truth(gt_dir, scene, class_ids)
            preds.append(Instances(np.zeros(0, dtype=np.int64), np.zeros((0, len(void)), dtype=bool),
                                   scores=np.zeros(0)))
            gts.append(gt)
            voids.append(void)
    return evaluate_instances(preds, gts, class_ids, iou_thresholds, kind="mask", void=voids,
                              min_region_size=min_region_size, class_names=class_names)
