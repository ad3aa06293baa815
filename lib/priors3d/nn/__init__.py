"""Reusable network pieces: anchors, matcher and samplers, 3D-RPN, 3D RoI pooling and box heads."""

from .anchors import AnchorGenerator, anchor_coverage, kmeans_anchor_sizes, shape_iou, split_anchor_sizes
from .backprojection import BackProjection, backproject_features, backproject_features_reference
from .matching import Matcher, random_subset, sample_labels
from .roi import (
    BoxClassifier,
    MultiLevelRoIPool,
    RoIHead,
    ProposalTargets,
    classifier_losses,
    decode_detections,
    jitter_boxes,
    roi_align_3d,
    roi_pool_3d,
    sample_proposals,
)
from .rpn import Proposals, RegionProposalNetwork, RPNHead, neighbourhood_max

__all__ = [
    "BackProjection",
    "backproject_features",
    "backproject_features_reference",
    "AnchorGenerator",
    "anchor_coverage",
    "kmeans_anchor_sizes",
    "shape_iou",
    "split_anchor_sizes",
    "Matcher",
    "random_subset",
    "sample_labels",
    "BoxClassifier",
    "MultiLevelRoIPool",
    "RoIHead",
    "ProposalTargets",
    "classifier_losses",
    "decode_detections",
    "jitter_boxes",
    "roi_align_3d",
    "roi_pool_3d",
    "sample_proposals",
    "Proposals",
    "RegionProposalNetwork",
    "RPNHead",
    "neighbourhood_max",
]
