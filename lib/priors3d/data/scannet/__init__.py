"""Real ScanNet data: RGB-D streams, annotation files, and a scene folder turned into a Scan.

- :mod:`.sens`: the ``<scene>.sens`` RGB-D stream (:func:`read_sens`, :func:`iter_sens_frames`,
  :func:`read_sens_header`, :func:`write_sens`);
- :mod:`.annotations`: meshes, over-segmentations, aggregations, the label map, ``<scene>.txt``, and the
  rule from ScanNet labels to the project's classes (:func:`scannet_class_id`, :func:`instance_labels`);
- :mod:`.scene`: a scene folder's files (:func:`scannet_scene_files`) and the conversion to a validated
  :class:`~priors3d.data.scan.Scan` (:func:`scan_from_scannet`);
- :mod:`.errors`: :class:`ScanNetFormatError` (a ``ValueError``), raised for every missing or malformed
  file, its message naming the file, the field and the offending value.

``docs/scannet.md`` says how to point the loader at a ScanNet download.
"""

from .annotations import (
    NYU40_TO_CLASS,
    RAW_CATEGORY_TO_CLASS,
    AggregatedObject,
    instance_labels,
    read_aggregation,
    read_axis_alignment,
    read_label_map,
    read_mesh,
    read_scene_info,
    read_segments,
    scannet_class_id,
)
from .errors import ScanNetFormatError
from .scene import LABEL_MAP_NAME, ScanNetScene, scan_from_scannet, scannet_scene_files
from .sens import (
    COLOR_COMPRESSION,
    DEPTH_COMPRESSION,
    SENS_VERSION,
    SensData,
    SensFrame,
    SensHeader,
    iter_sens_frames,
    read_sens,
    read_sens_header,
    write_sens,
)

__all__ = [
    "ScanNetFormatError",
    "SENS_VERSION",
    "COLOR_COMPRESSION",
    "DEPTH_COMPRESSION",
    "SensHeader",
    "SensFrame",
    "SensData",
    "read_sens_header",
    "iter_sens_frames",
    "read_sens",
    "write_sens",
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
    "LABEL_MAP_NAME",
    "ScanNetScene",
    "scannet_scene_files",
    "scan_from_scannet",
]
