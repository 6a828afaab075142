"""geometry.pipeline.duplicates and the report split: one car, one reported box."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geometry.boxes3d import corners_from_boxes
from geometry.detections import Detections
from geometry.pipeline.duplicates import duplicate_rows
from geometry.pipeline.report_thresholds import ReportThresholds
from geometry.pipeline.objects3d import Objects3D


def _objects(locations, score_3d=None) -> tuple[Detections, Objects3D]:
    loc = np.asarray(locations, np.float64)
    n = len(loc)
    dims = np.tile([1.5, 1.6, 3.9], (n, 1))
    ry = np.full(n, -np.pi / 2)  # driving away from the camera: length along z
    objs = Objects3D(location=loc, dimensions=dims, rotation_y=ry, alpha=ry.copy(),
                     corners=corners_from_boxes(loc, dims, ry), depth_coarse=loc[:, 2].copy(),
                     aligned=np.ones(n, bool), status=np.full(n, "ok"), align_status=np.full(n, "aligned"),
                     score_3d=None if score_3d is None else np.asarray(score_3d, np.float64))
    boxes = np.tile([100.0, 100.0, 200.0, 180.0], (n, 1))
    dets = Detections.from_outputs({"boxes_left": boxes, "boxes_right": boxes - 10, "scores": np.linspace(0.9, 0.5, n),
                                    "labels": np.ones(n, np.int64), "dimensions": dims, "alpha": ry,
                                    "keypoint_u": np.full(n, 150.0), "keypoint_corner": np.zeros(n, np.int64),
                                    "boundary_u": np.tile([100.0, 200.0], (n, 1))})
    return dets, objs


def test_the_less_confident_of_two_overlapping_boxes_is_the_duplicate() -> None:
    # 0 and 1 share most of their footprint; 2 stands apart; 1 has the higher 3D confidence
    dets, objs = _objects([[0.0, 1.6, 20.0], [0.3, 1.6, 20.6], [4.0, 1.6, 20.0]], score_3d=[0.4, 0.8, 0.1])
    assert list(duplicate_rows(dets, objs)) == [True, False, False]
    keep, record = ReportThresholds(score_3d=0.0).split(dets, objs)
    assert list(keep) == [False, True, True]  # reported as uncertain, not as an object


def test_without_a_3d_confidence_the_detection_score_decides() -> None:
    dets, objs = _objects([[0.0, 1.6, 20.0], [0.3, 1.6, 20.6]])
    assert list(duplicate_rows(dets, objs)) == [False, True]


def test_cars_side_by_side_or_nose_to_tail_are_not_duplicates() -> None:
    dets, objs = _objects([[0.0, 1.6, 20.0], [1.75, 1.6, 20.0], [0.0, 1.6, 24.1]], score_3d=[0.5, 0.6, 0.7])
    assert not duplicate_rows(dets, objs).any()


def test_rows_already_dropped_take_no_part() -> None:
    dets, objs = _objects([[0.0, 1.6, 20.0], [0.3, 1.6, 20.6]], score_3d=[0.4, 0.8])
    objs = replace(objs, status=np.array(["ok", "implausible"]))
    assert not duplicate_rows(dets, objs).any()
