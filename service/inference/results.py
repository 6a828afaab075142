"""The /detect result document, shared by the HTTP route, ``detect`` (local mode) and ``predict``.

One function builds it so that a pair gives the same objects whichever way it is run.
"""

from __future__ import annotations

import math
from typing import Any

from geometry.calib import RectifiedStereo
from geometry.kitti.records import DEFAULT_KITTI_SCORE, dropped_records, kitti_lines, object_records
from service.inference.detector import DetectResult, ModelInfo
from geometry.projection import add_image_corners


def _finite(value: Any) -> Any:
    """Non-finite floats have no JSON spelling: they become null (a failed estimate, not a number)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def result_document(result: DetectResult, info: ModelInfo, timing_ms: dict[str, float] | None = None,
                    stereo: RectifiedStereo | None = None) -> dict[str, Any]:
    """The JSON result document (docs/SERVICE.md) of one pair (``timing_ms`` omitted when None).

    With the pair's ``stereo``, each object also gets ``corners_left`` (:mod:`geometry.projection`)."""
    records = object_records(result.detections, result.objects, info.classes)
    doc: dict[str, Any] = {
        "objects": _finite(records),
        "dropped": _finite(dropped_records(result.detections, result.objects, info.classes)),
        "image": {"width": int(result.image_size[0]), "height": int(result.image_size[1])},
        "model": {"name": info.name, "version": info.version, "preset": info.preset},
    }
    if timing_ms is not None:
        doc["timing_ms"] = {k: round(float(v), 3) for k, v in timing_ms.items()}
    if stereo is not None:
        add_image_corners(doc, stereo)
    return doc


def result_kitti_text(result: DetectResult, info: ModelInfo, kitti_score: str = DEFAULT_KITTI_SCORE) -> str:
    """KITTI result lines (16 fields, with the score: ``geometry.kitti.records.kitti_objects``), one per
    object; empty when nothing."""
    lines = kitti_lines(result.detections, result.objects, info.classes, kitti_score=kitti_score)
    return "".join(line.rstrip("\n") + "\n" for line in lines)
