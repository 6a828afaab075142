"""The /detect result document of a :class:`DetectResult`, shared by the HTTP route, ``detect``
(local mode) and ``predict``: :mod:`geometry.kitti.predictions` builds it, so that a pair gives the
same objects whichever way it is run (``predict --checkpoint`` too)."""

from __future__ import annotations

from typing import Any

from geometry.calib import RectifiedStereo
from geometry.kitti.predictions import frame_document, frame_kitti_text
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.inference.detector import DetectResult
from service.inference.model_info import ModelInfo


def result_document(result: DetectResult, info: ModelInfo, timing_ms: dict[str, float] | None = None,
                    stereo: RectifiedStereo | None = None) -> dict[str, Any]:
    """The JSON result document (docs/SERVICE.md) of one pair (``timing_ms`` omitted when None).

    With the pair's ``stereo``, each object also gets ``corners_left`` (:mod:`geometry.projection`)."""
    model = {"name": info.name, "version": info.version, "preset": info.preset}
    return frame_document(result.detections, result.objects, info.classes, result.image_size, model,
                          timing_ms, stereo)


def result_kitti_text(result: DetectResult, info: ModelInfo, kitti_score: str = DEFAULT_KITTI_SCORE) -> str:
    """KITTI result lines (16 fields, with the score: ``geometry.kitti.records.kitti_objects``), one per
    object; empty when nothing."""
    return frame_kitti_text(result.detections, result.objects, info.classes, kitti_score)
