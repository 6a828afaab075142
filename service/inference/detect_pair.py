"""One stereo pair through the model in this process: what ``stereo-rcnn detect`` runs without ``--url``.

The same code path as POST /detect: the image headers are checked, OpenCV decodes, a
:class:`service.inference.detector.Detector` runs the pair, and the result is the same document
(:func:`service.inference.results.result_document`) and KITTI text.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from geometry.calib import RectifiedStereo
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from service.request.images import decode_pair, read_header


def detect_pair(model: str | Path, left_bytes: bytes, right_bytes: bytes, stereo: RectifiedStereo, *,
                backend: str, threads: int = 2, test_time_flip: bool = False, align: bool = True,
                score_threshold: float | None = None,
                kitti_score: str = DEFAULT_KITTI_SCORE) -> tuple[dict[str, Any], str]:
    """(JSON result document with its ``timing_ms``, KITTI text) of one encoded PNG/JPEG pair."""
    from service.inference.detector import Detector
    from service.inference.results import result_document, result_kitti_text

    detector = Detector(model, intra_op_threads=threads, backend=backend, test_time_flip=test_time_flip)
    t0 = time.perf_counter()
    left, right = decode_pair(left_bytes, read_header(left_bytes, "left"), right_bytes,
                              read_header(right_bytes, "right"))
    decode_ms = (time.perf_counter() - t0) * 1e3
    if left.shape != right.shape:
        raise ValueError(f"left is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
    result = detector.detect(left, right, stereo, align=align, score_threshold=score_threshold)
    timing = {"decode": decode_ms, **result.timing_ms, "total": (time.perf_counter() - t0) * 1e3}
    return (result_document(result, detector.info, timing, stereo),
            result_kitti_text(result, detector.info, kitti_score))
