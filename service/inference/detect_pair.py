"""One stereo pair through the model in this process: what ``stereo-rcnn detect`` runs without ``--url``.

The same code path as POST /detect: the image headers are checked, OpenCV decodes, a raw rig's pair
is rectified (:mod:`service.inference.answer`), a :class:`service.inference.detector.Detector` runs
it, and the result is the same document and KITTI text, with the same thresholds.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from geometry.calib import RectifiedStereo
from geometry.kitti.records import DEFAULT_KITTI_SCORE
from geometry.stereo_calibration import StereoCalibration
from service.request.images import decode_pair, read_header


def detect_pair(model: str | Path, left_bytes: bytes, right_bytes: bytes, camera: RectifiedStereo | StereoCalibration,
                *, backend: str, threads: int = 2, test_time_flip: bool = False, align: bool = True,
                score_threshold: float | None = None, min_score_3d: float | None = None,
                kitti_score: str = DEFAULT_KITTI_SCORE) -> tuple[dict[str, Any], str, Any]:
    """(JSON result document with its ``timing_ms``, KITTI text, what projects its 3D points into the
    submitted left image) of one encoded PNG/JPEG pair."""
    from service.inference.answer import answer_document, pair_camera, run_pair
    from service.inference.detector import Detector
    from service.inference.results import report_thresholds, result_kitti_text

    detector = Detector(model, intra_op_threads=threads, backend=backend, test_time_flip=test_time_flip)
    t0 = time.perf_counter()
    left, right = decode_pair(left_bytes, read_header(left_bytes, "left"), right_bytes,
                              read_header(right_bytes, "right"))
    decode_ms = (time.perf_counter() - t0) * 1e3
    if left.shape != right.shape:
        raise ValueError(f"left is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
    pair = pair_camera(camera, left.shape[1], left.shape[0])
    result, stages = run_pair(detector, left, right, pair, align=align)
    timing = {"decode": decode_ms, **stages, "total": (time.perf_counter() - t0) * 1e3}
    thresholds = report_thresholds(detector.info, score_threshold, min_score_3d)
    return (answer_document(result, detector, timing, pair, thresholds),
            result_kitti_text(result, detector.info, kitti_score, thresholds), pair.projector)
