"""Evaluation metrics.

- :mod:`.surface`: distances between reconstructed and true surfaces;
- :mod:`.instances`: instance and detection AP with the ScanNet benchmark's semantics;
- :mod:`.benchmark_files`: the benchmark's prediction and ground-truth file format;
- :mod:`.semantic`: confusion matrices and mean IoU of per-pixel or per-voxel labels.
"""

from .benchmark_files import (
    BenchmarkFileError,
    evaluate_folders,
    ground_truth_ids,
    read_ground_truth,
    read_predictions,
    write_ground_truth,
    write_predictions,
)
from .instances import (
    SCANNET_BENCHMARK_CLASS_IDS,
    SCANNET_BENCHMARK_CLASS_NAMES,
    SCANNET_MIN_REGION_SIZE,
    APTable,
    InstanceMatches,
    Instances,
    average_precision,
    default_class_names,
    evaluate_instances,
    match_instances,
    match_predictions,
)
from .semantic import confusion_matrix, mean_iou, pixel_accuracy, semantic_iou
from .surface import chamfer_distance, mesh_chamfer_distance, point_to_mesh_distance

__all__ = [
    "chamfer_distance", "mesh_chamfer_distance", "point_to_mesh_distance",
    "Instances", "APTable", "average_precision", "InstanceMatches", "match_instances", "match_predictions",
    "evaluate_instances", "default_class_names",
    "SCANNET_BENCHMARK_CLASS_IDS", "SCANNET_BENCHMARK_CLASS_NAMES", "SCANNET_MIN_REGION_SIZE",
    "BenchmarkFileError", "write_predictions", "read_predictions", "ground_truth_ids", "write_ground_truth",
    "read_ground_truth", "evaluate_folders",
    "confusion_matrix", "semantic_iou", "mean_iou", "pixel_accuracy",
]
