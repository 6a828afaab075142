"""One pair's answer, the same for POST /detect, ``stereo-rcnn detect`` and the web page.

The camera is a rectified pair (a KITTI calib file, the intrinsics fields) or a raw rig (an OpenCV
stereo calibration), which is rectified first (:mod:`service.inference.rectifier`); the network and
the geometry always see a rectified pair. The answer's 3D values are in the rectified frame
(``frame: "rect"``) or, for a raw rig, in its raw left camera's frame (``"raw_left"``), and its
``corners_left`` are drawn into the submitted left image. The thresholds say which boxes are
``objects`` and which ``uncertain`` (:mod:`geometry.pipeline.report_thresholds`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from geometry.calib import RectifiedStereo
from geometry.pipeline.report_thresholds import ReportThresholds
from geometry.rectification import Rectification, rectify
from geometry.stereo_calibration import StereoCalibration
from service.inference.detector import DetectResult, Detector
from service.inference.rectifier import RectificationCache
from service.inference.results import result_document


@dataclass(frozen=True)
class PairCamera:
    """``stereo``: the rectified pair the network sees; ``rectification``: a raw rig's (None for a
    pair that came rectified)."""

    stereo: RectifiedStereo
    rectification: Rectification | None = None

    @property
    def frame(self) -> str:
        return "rect" if self.rectification is None else "raw_left"

    @property
    def projector(self):
        """What projects the answer's 3D points into the submitted left image."""
        return self.stereo if self.rectification is None else self.rectification


def pair_camera(camera: RectifiedStereo | StereoCalibration, width: int, height: int,
                cache: RectificationCache | None = None) -> PairCamera:
    """The :class:`PairCamera` of a parsed calibration for ``width`` x ``height`` images
    (``CalibrationError`` for a raw rig that cannot be rectified at that size)."""
    if isinstance(camera, RectifiedStereo):
        return PairCamera(camera)
    rectification = cache.get(camera, width, height) if cache is not None else rectify(camera, width, height)
    return PairCamera(rectification.stereo, rectification)


def run_pair(detector: Detector, left_rgb: np.ndarray, right_rgb: np.ndarray, camera: PairCamera, *,
             align: bool = True) -> tuple[DetectResult, dict[str, float]]:
    """The pipeline on one decoded pair as submitted: rectified first for a raw rig, the 3D values then
    taken to its raw left frame. Returns the result and the stage times (ms) after decoding."""
    timing: dict[str, float] = {}
    if camera.rectification is not None:
        t0 = time.perf_counter()
        left_rgb, right_rgb = camera.rectification.rectify_images(left_rgb, right_rgb)
        timing["rectify"] = (time.perf_counter() - t0) * 1e3
    # every detection is solved: the thresholds only say which go to ``objects`` and which to ``uncertain``
    result = detector.detect(left_rgb, right_rgb, camera.stereo, align=align)
    if camera.rectification is not None:
        result = replace(result, objects=camera.rectification.to_raw_frame(result.objects))
    return result, {**timing, **result.timing_ms}


def answer_document(result: DetectResult, detector: Detector, timing: dict[str, float] | None, camera: PairCamera,
                    thresholds: ReportThresholds | None) -> dict[str, Any]:
    """The JSON answer: :func:`service.inference.results.result_document` with the frame of its 3D
    values and, for a raw rig, the rectified images it was computed in."""
    document = result_document(result, detector.info, timing, camera.projector, thresholds)
    document["frame"] = camera.frame
    if camera.rectification is not None:
        document["rectified"] = camera.rectification.public()
    return document
