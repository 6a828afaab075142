"""The /detect result document of a :class:`DetectResult`, shared by the HTTP route, ``detect``
(local mode) and ``predict``: :mod:`geometry.kitti.predictions` builds it, so that a pair gives the
same objects whichever way it is run (``predict --checkpoint`` too)."""

from __future__ import annotations

from typing import Any

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.kitti.predictions import frame_document, frame_kitti_text
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from geometry.pipeline.report_thresholds import ReportThresholds
from service.inference.detector import DetectResult
from service.inference.model_info import ModelInfo


def report_thresholds(info: ModelInfo, score: float | None = None, score_3d: float | None = None) -> ReportThresholds:
    """The thresholds of an answer: ``score`` and ``score_3d`` as given (the request's, else the
    server's), the 3D one else the model's recommendation (``confidence_3d.min_score_3d``)."""
    if score_3d is None and info.confidence_3d is not None:
        score_3d = info.confidence_3d.min_score_3d
    return ReportThresholds(score=score, score_3d=score_3d)


def score_3d_skipped(result: DetectResult, info: ModelInfo) -> str | None:
    """Why a result has no 3D confidence to threshold (None when it has one)."""
    if result.objects.score_3d is not None:
        return None
    if info.confidence_3d is None:
        return "this model has no fitted 3D confidence (stereo-rcnn fit-confidence)"
    return "align=false: the 3D confidence needs the dense alignment"


def result_document(result: DetectResult, info: ModelInfo, timing_ms: dict[str, float] | None = None,
                    stereo: RectifiedStereo | None = None, thresholds: ReportThresholds | None = None
                    ) -> dict[str, Any]:
    """The JSON result document (docs/SERVICE.md) of one pair (``timing_ms`` omitted when None).

    With the pair's ``stereo``, each object also gets ``corners_left`` (:mod:`geometry.projection`);
    with ``thresholds``, the boxes below them are in ``uncertain``."""
    model = {"name": info.name, "version": info.version, "preset": info.preset}
    return frame_document(result.detections, result.objects, info.classes, result.image_size, model,
                          timing_ms, stereo, thresholds, score_3d_skipped(result, info))


def reported(result: DetectResult, thresholds: ReportThresholds | None, info: ModelInfo) -> DetectResult:
    """The rows of ``result`` that ``thresholds`` report in ``objects`` (all without thresholds)."""
    if thresholds is None:
        return result
    keep, _ = thresholds.split(result.detections, result.objects, score_3d_skipped(result, info))
    rows = np.flatnonzero(keep)
    return DetectResult(result.detections[rows], result.objects.take(rows), result.image_size, result.timing_ms)


def result_kitti_text(result: DetectResult, info: ModelInfo, kitti_score: str = DEFAULT_KITTI_SCORE,
                      thresholds: ReportThresholds | None = None) -> str:
    """KITTI result lines (16 fields, with the score: ``geometry.kitti.records.kitti_objects``), one per
    object of ``objects`` (``thresholds``: :func:`reported`); empty when nothing."""
    shown = reported(result, thresholds, info)
    return frame_kitti_text(shown.detections, shown.objects, info.classes, kitti_score)
