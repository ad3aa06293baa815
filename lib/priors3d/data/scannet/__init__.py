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

# The package's names are its modules' own public names (each module's ``__all__``), listed once there.
from . import annotations, scene, sens
from .annotations import *  # noqa: F401,F403
from .errors import ScanNetFormatError
from .scene import *  # noqa: F401,F403
from .sens import *  # noqa: F401,F403

__all__ = ["ScanNetFormatError", *sens.__all__, *annotations.__all__, *scene.__all__]
