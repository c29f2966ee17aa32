"""Choosing the segmentation backend that `SegmentationConfig.backend` names."""

from __future__ import annotations

from services.perception.learned_segmentation import LearnedSegmenter
from services.perception.segmentation import (
    ClassicalSegmenter,
    SegmentationConfig,
    Segmenter,
    YoloOnnxSegmenter,
)

__all__ = ["make_segmenter"]


def make_segmenter(config: SegmentationConfig) -> Segmenter:
    if config.backend == "yolo_onnx":
        return YoloOnnxSegmenter(config)
    if config.backend == "learned":
        return LearnedSegmenter(config)
    return ClassicalSegmenter(config)
