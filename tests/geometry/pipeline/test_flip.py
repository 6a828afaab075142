"""geometry.pipeline.flip: the flipped pair's boxes come back to the original pair and average with its own."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.detections import Detections
from geometry.pipeline.flip import flipped_pair, merge_flipped, mirror_boxes

W = 1242


def _dets(left: np.ndarray, right: np.ndarray, scores=None, labels=None, projected: bool = True) -> Detections:
    n = len(left)
    return Detections(
        scores=np.linspace(0.9, 0.5, n) if scores is None else np.asarray(scores),
        labels=np.ones(n, np.int64) if labels is None else np.asarray(labels),
        boxes_left=np.asarray(left, np.float32), boxes_right=np.asarray(right, np.float32),
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)), alpha=np.linspace(-1, 1, n), keypoint_u=np.full(n, 500.0),
        keypoint_corner=np.zeros(n, np.int64), boundary_u=np.zeros((n, 2)),
        projected_boxes_left=np.asarray(left, np.float32) - [2, 0, -2, 0] if projected else None,
        projected_boxes_right=np.asarray(right, np.float32) - [2, 0, -2, 0] if projected else None)


def _seen_flipped(d: Detections) -> Detections:
    """What a perfect network finds on the flipped pair: the same cars, views swapped and mirrored."""
    return replace(d, boxes_left=mirror_boxes(d.boxes_right, W), boxes_right=mirror_boxes(d.boxes_left, W),
                   projected_boxes_left=mirror_boxes(d.projected_boxes_right, W),
                   projected_boxes_right=mirror_boxes(d.projected_boxes_left, W))


PLAIN = _dets([[100, 150, 300, 260], [700, 170, 760, 210]], [[60, 150, 260, 260], [690, 170, 750, 210]])


def test_mirroring_twice_is_the_identity():
    boxes = np.array([[0, 10, 5, 20], [100.5, 3, 1241, 50]], np.float32)
    np.testing.assert_allclose(mirror_boxes(mirror_boxes(boxes, W), W), boxes)
    np.testing.assert_allclose(mirror_boxes(boxes, W)[0], [1236, 10, 1241, 20])
    left, right = np.arange(24).reshape(2, 4, 3), 100 + np.arange(24).reshape(2, 4, 3)
    fl, fr = flipped_pair(left, right)
    np.testing.assert_array_equal(fl[:, 0], right[:, -1])
    np.testing.assert_array_equal(flipped_pair(fl, fr)[0], left)
    assert fl.flags["C_CONTIGUOUS"] and fr.flags["C_CONTIGUOUS"]


def test_a_perfect_second_look_changes_nothing():
    merged = merge_flipped(PLAIN, _seen_flipped(PLAIN), W)
    for name in ("boxes_left", "boxes_right", "projected_boxes_left", "projected_boxes_right"):
        np.testing.assert_allclose(getattr(merged, name), getattr(PLAIN, name), atol=1e-4)


def _shifted(d: Detections, shift) -> Detections:
    """Every box of ``d`` moved by ``shift`` (x1 y1 x2 y2)."""
    shift = np.float32(shift)
    return replace(d, **{n: getattr(d, n) + shift for n in
                         ("boxes_left", "boxes_right", "projected_boxes_left", "projected_boxes_right")})


def test_the_projected_boxes_are_the_mean_of_both_looks_and_nothing_else_changes():
    # the flipped pass sees every edge 4 px further right and 2 px lower in its own (mirrored) images
    flipped = replace(_shifted(_seen_flipped(PLAIN), [4, 2, 4, 2]), dimensions=PLAIN.dimensions * 1.2,
                      alpha=PLAIN.alpha + 0.5, scores=PLAIN.scores * 0.5)
    merged = merge_flipped(PLAIN, flipped, W)
    back = np.float32([-2, 1, -2, 1])  # half of the shift, mirrored: x moves left, y stays down
    np.testing.assert_allclose(merged.projected_boxes_left, PLAIN.projected_boxes_left + back, atol=1e-4)
    np.testing.assert_allclose(merged.projected_boxes_right, PLAIN.projected_boxes_right + back, atol=1e-4)
    # a both-box model's label boxes are its 2D result: the plain pass's, like every other output
    for name in ("boxes_left", "boxes_right", "scores", "labels", "dimensions", "alpha", "keypoint_u",
                 "keypoint_corner", "boundary_u"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(PLAIN, name))


def test_a_model_without_projected_boxes_averages_its_label_boxes():
    plain = _dets(PLAIN.boxes_left, PLAIN.boxes_right, projected=False)
    merged = merge_flipped(plain, _shifted(_seen_flipped(plain), [4, 2, 4, 2]), W)
    np.testing.assert_allclose(merged.boxes_left, plain.boxes_left + [-2, 1, -2, 1], atol=1e-4)
    np.testing.assert_allclose(merged.boxes_right, plain.boxes_right + [-2, 1, -2, 1], atol=1e-4)
    assert np.isnan(merged.projected_boxes_left).all() and np.isnan(merged.projected_boxes_right).all()


def test_unmatched_detections_keep_their_boxes_and_extra_flipped_ones_are_dropped():
    seen = _seen_flipped(PLAIN)
    far = _seen_flipped(_dets([[900, 100, 1000, 200]], [[880, 100, 980, 200]]))
    # the first car seen as another class, the second 30 px off (IoU < 0.7), plus a stray box
    flipped = Detections.concatenate([replace(seen[:1], labels=np.array([2])),
                                      _shifted(seen[1:], [30, 0, 30, 0]), far])
    merged = merge_flipped(PLAIN, flipped, W)
    assert len(merged) == len(PLAIN)
    np.testing.assert_array_equal(merged.projected_boxes_left, PLAIN.projected_boxes_left)
    assert merge_flipped(PLAIN, flipped[:0], W) is PLAIN
    assert len(merge_flipped(PLAIN[:0], flipped, W)) == 0


def test_one_flipped_detection_serves_one_plain_detection():
    # two plain duplicates of one car: the higher-scored one gets the second look
    dup = Detections.concatenate([PLAIN[:1], replace(PLAIN[:1], scores=np.array([0.95]))])
    flipped = _shifted(_seen_flipped(PLAIN[:1]), [-6, 0, -6, 0])  # mirrored back: 6 px right
    merged = merge_flipped(dup, flipped, W)
    np.testing.assert_allclose(merged.projected_boxes_left[0], PLAIN.projected_boxes_left[0])
    np.testing.assert_allclose(merged.projected_boxes_left[1], PLAIN.projected_boxes_left[0] + [3, 0, 3, 0])


@pytest.mark.parametrize("min_iou, moved", [(0.5, [True, True]), (0.85, [True, False]), (0.95, [False, False])])
def test_the_match_threshold_decides_who_is_the_same_car(min_iou, moved):
    # 8 px off: left-box IoU 0.92 / 0.76 for the two cars
    merged = merge_flipped(PLAIN, _shifted(_seen_flipped(PLAIN), [8, 0, 8, 0]), W, min_iou=min_iou)
    assert (np.abs(merged.projected_boxes_left - PLAIN.projected_boxes_left).max(axis=1) > 0).tolist() == moved
