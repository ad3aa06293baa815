"""ScanNet's annotation files: meshes, over-segmentations, object aggregations, the label map, scene info.

What each file is and which function reads it:

- ``<scene>_vh_clean_2.ply``: :func:`read_mesh` (vertices in the order the label files use);
- ``<scene>_vh_clean_2.0.010000.segs.json``: :func:`read_segments` (one segment id per mesh vertex);
- ``<scene>.aggregation.json`` / ``<scene>_vh_clean.aggregation.json``: :func:`read_aggregation`
  (objects: a raw label and a list of segments);
- ``scannetv2-labels.combined.tsv``: :func:`read_label_map` (raw category -> nyu40id, ...);
- ``<scene>.txt``: :func:`read_scene_info` (``key = value`` lines) and :func:`read_axis_alignment`
  (its ``axisAlignment`` matrix).

:func:`instance_labels` combines segments, aggregation and label map into per-vertex semantic ids in
the project's class set (:mod:`priors3d.classes`) and per-vertex instance ids; :func:`scannet_class_id`
is the one rule that turns a ScanNet label into one of our classes (see its docstring for the mapping
and the reasons). Every problem with a file raises
:class:`~priors3d.data.scannet.errors.ScanNetFormatError` (a ``ValueError``) naming the file and field.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from ...classes import CLASSES, VOID_ID, class_by_name
from ...geometry import check_pose
from .errors import ScanNetFormatError, field_error

__all__ = [
    "read_mesh",
    "read_segments",
    "AggregatedObject",
    "read_aggregation",
    "read_label_map",
    "read_scene_info",
    "read_axis_alignment",
    "NYU40_TO_CLASS",
    "RAW_CATEGORY_TO_CLASS",
    "scannet_class_id",
    "instance_labels",
]


def read_mesh(ply_path, require_colors: bool = True):
    """Read a ScanNet mesh (``*_vh_clean_2.ply``) as a ``trimesh.Trimesh``, vertex order preserved.

    The mesh is loaded without any processing (no vertex merging or reordering), so vertex ``i`` is
    the ``i``-th vertex of the file, the one the segment / label files refer to.
    ``mesh.vertices`` is (V, 3) float64 metres, ``mesh.faces`` (F, 3) int64, and
    ``mesh.visual.vertex_colors`` (V, 4) uint8 RGBA.

    Raises ScanNetFormatError naming the file if it cannot be read as a triangle mesh, or (with
    ``require_colors``) if it has no per-vertex colours.
    """
    import trimesh

    ply_path = Path(ply_path)
    if not ply_path.is_file():
        raise FileNotFoundError(f"{ply_path}: no such mesh file")
    try:
        mesh = trimesh.load(ply_path, file_type="ply", process=False, force="mesh")
    except Exception as e:
        raise ScanNetFormatError(f"{ply_path}: cannot be read as a PLY mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise ScanNetFormatError(f"{ply_path}: field vertex holds no vertices (not a triangle mesh)")
    if require_colors and getattr(mesh.visual, "kind", None) != "vertex":
        raise ScanNetFormatError(f"{ply_path}: field vertex has no red/green/blue colour properties")
    return mesh


def _load_json(path, what: str):
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what} file") from None
    try:
        return path, json.loads(text)
    except json.JSONDecodeError as e:
        raise ScanNetFormatError(f"{path}: is not valid JSON ({e})") from None


def _int_list(path, field_name: str, value) -> np.ndarray:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        found = type(value).__name__ if not isinstance(value, list) else "a list with non-integers"
        raise field_error(path, field_name, found, "must be a list of integers")
    arr = np.array(value, dtype=np.int64)
    if arr.size and arr.min() < 0:
        raise field_error(path, field_name, int(arr.min()), "must hold non-negative ids")
    return arr


def read_segments(segs_json, num_vertices: int | None = None) -> np.ndarray:
    """Read an over-segmentation file (``*_vh_clean_2.0.010000.segs.json``, key ``segIndices``).

    Returns (V,) int64: the segment id of each mesh vertex (ids are arbitrary non-negative integers,
    not contiguous). With ``num_vertices``, checks that V matches the mesh.

    Raises ScanNetFormatError naming the file and key (invalid JSON, missing ``segIndices``, non-integer
    or negative entries, wrong length).
    """
    path, obj = _load_json(segs_json, "segments")
    if not isinstance(obj, dict) or "segIndices" not in obj:
        raise ScanNetFormatError(f"{path}: missing key 'segIndices' (not a ScanNet segments file)")
    seg = _int_list(path, "segIndices", obj["segIndices"])
    if num_vertices is not None and len(seg) != num_vertices:
        raise field_error(path, "segIndices length", len(seg), f"differs from the mesh's {num_vertices} vertices")
    return seg


class AggregatedObject(NamedTuple):
    """One annotated object: ``object_id`` (0-based int), raw ``label`` string, ``segments`` (S,) int64."""

    object_id: int
    label: str
    segments: np.ndarray


def read_aggregation(agg_json) -> list[AggregatedObject]:
    """Read an object aggregation file (``*.aggregation.json`` / ``*_vh_clean.aggregation.json``).

    Each entry of ``segGroups`` needs ``objectId`` (int), ``label`` (str, a raw ScanNet category) and
    ``segments`` (list of segment ids). Returns one :class:`AggregatedObject` per group, in file order.

    Raises ScanNetFormatError naming the file and field for invalid JSON, a missing key, a wrong type,
    or a repeated ``objectId``.
    """
    path, obj = _load_json(agg_json, "aggregation")
    if not isinstance(obj, dict) or "segGroups" not in obj:
        raise ScanNetFormatError(f"{path}: missing key 'segGroups' (not a ScanNet aggregation file)")
    groups = obj["segGroups"]
    if not isinstance(groups, list):
        raise field_error(path, "segGroups", type(groups).__name__, "must be a list")
    out, seen = [], set()
    for i, g in enumerate(groups):
        if not isinstance(g, dict):
            raise field_error(path, f"segGroups[{i}]", type(g).__name__, "must be an object")
        for key in ("objectId", "label", "segments"):
            if key not in g:
                raise ScanNetFormatError(f"{path}: segGroups[{i}] is missing key {key!r}")
        oid, label = g["objectId"], g["label"]
        if isinstance(oid, bool) or not isinstance(oid, int) or oid < 0:
            raise field_error(path, f"segGroups[{i}].objectId", oid, "must be a non-negative integer")
        if oid in seen:
            raise field_error(path, f"segGroups[{i}].objectId", oid, "is repeated")
        if not isinstance(label, str):
            raise field_error(path, f"segGroups[{i}].label", label, "must be a string")
        seen.add(oid)
        out.append(AggregatedObject(oid, label, _int_list(path, f"segGroups[{i}].segments", g["segments"])))
    return out


def read_label_map(tsv, key: str = "raw_category", value: str = "nyu40id") -> dict:
    """Read ``scannetv2-labels.combined.tsv`` as a dict from column ``key`` to column ``value``.

    The file is tab-separated with a header row (columns include ``raw_category``, ``category``,
    ``nyu40id``, ``nyu40class``, ``eigen13id``, ``ShapeNetCore55``, ``mpcat40``...). Rows with an empty
    ``value`` are skipped. Values are ``int`` when every non-empty value of the column is an integer
    (e.g. ``nyu40id``), else ``str``.

    Raises ScanNetFormatError naming the file for a missing column or a key mapped to two values.
    """
    path = Path(tsv)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f, delimiter="\t")
            rows = list(reader)
            columns = list(reader.fieldnames or [])
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such label map file") from None
    for col in (key, value):
        if col not in columns:
            raise ScanNetFormatError(f"{path}: missing column {col!r}; columns are {columns}")
    pairs = [(r[key], (r[value] or "").strip()) for r in rows if (r[value] or "").strip() != ""]
    try:
        converted = [(k, int(v)) for k, v in pairs]
    except ValueError:
        converted = pairs
    out: dict = {}
    for k, v in converted:
        if k in out and out[k] != v:
            raise field_error(path, f"{value} of {key}={k!r}", v, f"conflicts with an earlier row ({out[k]!r})")
        out[k] = v
    return out


def read_scene_info(txt) -> dict[str, str]:
    """Read a scene's ``<scene>.txt``: one ``key = value`` line per entry (``axisAlignment``,
    ``colorWidth``, ``numDepthFrames``, ``sceneType``, ...).

    Returns a dict from key to the value's text, both stripped; blank lines are skipped.
    Raises FileNotFoundError for a missing file, ScanNetFormatError naming the file and line for a
    line without ``=`` or a key given twice.
    """
    path = Path(txt)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such scene info file") from None
    info: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise field_error(path, f"line {number}", line, "must read 'key = value'")
        if key in info:
            raise field_error(path, key, value.strip(), f"is given twice (line {number})")
        info[key] = value.strip()
    return info


def read_axis_alignment(txt) -> np.ndarray | None:
    """The ``axisAlignment`` matrix of a scene's ``<scene>.txt``, or None when the file has none.

    ScanNet stores it as 16 numbers, a row-major 4 x 4 rigid transform that rotates the scene about
    z (and shifts it) so that its walls run along the x and y axes: a mesh point ``p`` maps to
    ``A @ [p, 1]``, a camera-to-world pose ``T`` to ``A @ T``. Test scenes (``scans_test``) carry none.

    Returns (4, 4) float64 or None. Raises FileNotFoundError for a missing file, ScanNetFormatError
    naming the file and field when the entry is not 16 finite numbers forming a rigid transform.
    """
    path = Path(txt)
    value = read_scene_info(path).get("axisAlignment")
    if value is None:
        return None
    try:
        numbers = [float(v) for v in value.split()]
    except ValueError:
        raise field_error(path, "axisAlignment", value, "must be 16 numbers") from None
    if len(numbers) != 16 or not all(np.isfinite(numbers)):
        raise field_error(path, "axisAlignment", value, "must be 16 finite numbers (a row-major 4x4 matrix)")
    matrix = np.array(numbers, dtype=np.float64).reshape(4, 4)
    try:
        return check_pose(matrix, "axisAlignment")
    except ValueError as e:
        raise field_error(path, "axisAlignment", value, f"is not a rigid transform ({e})") from None


#: NYU40 id -> our class name (every other NYU40 id is void). See :func:`scannet_class_id`.
NYU40_TO_CLASS: dict[int, str] = {
    1: "wall",
    2: "floor",
    3: "cabinet",
    5: "chair",
    6: "sofa",
    7: "table",
    10: "bookshelf",
    14: "table",  # desk
    25: "display",  # television
    36: "bathtub",
}

#: raw ScanNet category (lower case) -> our class name, for objects that NYU40 lumps into
#: ``otherfurniture`` (39) / ``otherprop`` (40). Checked before :data:`NYU40_TO_CLASS`.
RAW_CATEGORY_TO_CLASS: dict[str, str] = {
    "trash can": "trashbin",
    "trash bin": "trashbin",
    "trashcan": "trashbin",
    "garbage bin": "trashbin",
    "garbage can": "trashbin",
    "wastebasket": "trashbin",
    "waste basket": "trashbin",
    "waste bin": "trashbin",
    "recycling bin": "trashbin",
    "recycle bin": "trashbin",
    "monitor": "display",
    "computer monitor": "display",
    "tv": "display",
    "television": "display",
    "display": "display",
}


def scannet_class_id(raw_category: str | None, nyu40id: int | None) -> int:
    """The project's semantic id (:mod:`priors3d.classes`) for a ScanNet object label.

    The rule, in order:

    1. the raw category (lower-cased, stripped) is looked up in :data:`RAW_CATEGORY_TO_CLASS`. This is
       needed because NYU40 has no trash-bin class (ScanNet's "trash can" maps to NYU40 39
       ``otherfurniture``) and files computer monitors under ``otherprop``, while RevealNet / Scan2CAD's
       trashbin and display classes (ShapeNet "trash bin" and "display"/monitor) contain them;
    2. otherwise the NYU40 id is looked up in :data:`NYU40_TO_CLASS`: wall 1, floor 2, cabinet 3,
       chair 5, sofa 6, table 7 and desk 14 (ShapeNet's table category includes desks), bookshelf 10,
       television 25 (a display), bathtub 36;
    3. everything else (including unknown labels, ``nyu40id`` None/0, beds, doors, ...) is void (0).
    """
    if raw_category is not None:
        name = RAW_CATEGORY_TO_CLASS.get(raw_category.strip().lower())
        if name is not None:
            return class_by_name(name).id
    if nyu40id is not None:
        name = NYU40_TO_CLASS.get(int(nyu40id))
        if name is not None:
            return class_by_name(name).id
    return VOID_ID


def instance_labels(
    seg_ids: np.ndarray,
    aggregation: Sequence[AggregatedObject],
    label_map: Mapping[str, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex semantic and instance ids from segments, an aggregation and a label map.

    Args:
        seg_ids: (V,) integer segment id per vertex (:func:`read_segments`).
        aggregation: objects from :func:`read_aggregation`.
        label_map: raw category -> NYU40 id (:func:`read_label_map` with its defaults).

    Returns:
        semantic: (V,) int64 ids in our class set (:func:`scannet_class_id`); 0 = void, which covers
            vertices in no object and objects whose label maps to none of our classes.
        instance: (V,) int64, ``object_id + 1`` for vertices of *thing* objects (as ScanNet's
            benchmark numbers instances from 1), 0 elsewhere: void, wall and floor have no instances.

    Segment ids of the aggregation that no vertex has are ignored. Should two objects claim the same
    segment, the later one in the aggregation wins.
    """
    seg_ids = np.asarray(seg_ids)
    if seg_ids.ndim != 1 or not np.issubdtype(seg_ids.dtype, np.integer):
        raise ValueError(f"seg_ids must be a (V,) integer array, got shape {seg_ids.shape} {seg_ids.dtype}")
    is_thing = {c.id: c.is_thing for c in CLASSES}
    semantic = np.zeros(len(seg_ids), dtype=np.int64)
    instance = np.zeros(len(seg_ids), dtype=np.int64)
    for obj in aggregation:
        sem = scannet_class_id(obj.label, label_map.get(obj.label))
        mask = np.isin(seg_ids, np.asarray(obj.segments, dtype=np.int64))
        semantic[mask] = sem
        instance[mask] = obj.object_id + 1 if is_thing[sem] else 0
    return semantic, instance
