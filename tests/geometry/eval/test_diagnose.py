"""geometry.eval.diagnose: ground-truth substitution finds the output group that limits the 3D boxes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.kitti.dataset import KittiFolder
from geometry.detections import Detections
from geometry.eval.diagnose import (VARIANTS, DiagnoseAccumulator, format_output_errors, format_summary, label_box_truth,
                               match_to_labels, output_errors, substitute, wrong_box_causes)
from geometry.eval.kitti_eval import evaluate
from geometry.kitti.labels import labels_to_arrays
from geometry.eval.oracle import truth_measurements
from geometry.synth.dataset import generate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnose_synth")
    generate_dataset(out, 4, seed=21, val_fraction=1.0, progress=False)
    return out


def _frames(dataset):
    folder = KittiFolder(dataset)
    for fid in folder.split_ids("val"):
        labels = folder.labels(fid)
        left, right = folder.read_left(fid), folder.read_right(fid)
        stereo = folder.calib(fid).stereo
        arr = labels_to_arrays(labels)
        cars = np.flatnonzero(arr["type"] == "Car")
        truth = truth_measurements(arr, cars, stereo, (left.shape[1], left.shape[0]))
        # distinct scores: AP needs a ranking (equal scores give a single recall threshold)
        truth = replace(truth, scores=np.linspace(0.99, 0.6, len(truth)))
        yield labels, stereo, left, right, truth


def test_match_is_greedy_by_score_and_one_to_one():
    gt = np.array([[0, 0, 10, 10], [100, 100, 120, 130]], float)
    boxes = np.array([[0, 0, 10, 9], [0, 0, 10, 10], [101, 100, 120, 130], [300, 0, 310, 10]], float)
    scores = np.array([0.5, 0.9, 0.8, 0.99])
    np.testing.assert_array_equal(match_to_labels(boxes, scores, gt), [-1, 0, 1, -1])
    assert match_to_labels(boxes[:0], scores[:0], gt).shape == (0,)
    np.testing.assert_array_equal(match_to_labels(boxes, scores, gt[:0]), [-1, -1, -1, -1])


def test_substitute_changes_only_the_named_fields_of_matched_rows():
    n = 3
    dets = Detections(scores=np.ones(n), labels=np.ones(n, dtype=np.int64), boxes_left=np.zeros((n, 4)),
                      boxes_right=np.zeros((n, 4)), dimensions=np.zeros((n, 3)), alpha=np.zeros(n),
                      keypoint_u=np.zeros(n), keypoint_corner=np.zeros(n, dtype=np.int64), boundary_u=np.zeros((n, 2)))
    truth = replace(dets[:2], dimensions=np.array([[1.5, 1.6, 3.9], [1.4, 1.7, 4.2]]), alpha=np.array([1.0, 2.0]))
    out = substitute(dets, truth, np.array([1, -1, 0]), ("dimensions",))
    np.testing.assert_allclose(out.dimensions, [[1.4, 1.7, 4.2], [0, 0, 0], [1.5, 1.6, 3.9]], rtol=1e-6)
    np.testing.assert_array_equal(out.alpha, dets.alpha)
    assert substitute(dets, truth, np.full(3, -1), VARIANTS["all"]) is dets
    # one dimension alone: the other columns stay the network's
    out = substitute(dets, truth, np.array([1, -1, 0]), VARIANTS["length"])
    np.testing.assert_allclose(out.dimensions, [[0, 0, 4.2], [0, 0, 0], [0, 0, 3.9]], rtol=1e-6)
    out = substitute(dets, truth, np.array([1, -1, 0]), ("dimension_w", "dimension_l"))
    np.testing.assert_allclose(out.dimensions, [[0, 1.7, 4.2], [0, 0, 0], [0, 1.6, 3.9]], rtol=1e-6)
    np.testing.assert_array_equal(dets.dimensions, 0)  # the input is not modified


def test_perfect_detections_score_the_same_in_every_variant(dataset):
    # without alignment the estimator is exact on perfect measurements, so this checks the
    # substitution and scoring alone (the alignment's own accuracy is the oracle's business)
    acc = DiagnoseAccumulator(("Car",), align=False)
    for labels, stereo, left, right, truth in _frames(dataset):
        acc.add_frame(truth, labels, stereo, left, right)
    s = acc.summary()
    # a heavily truncated car's projected box can miss its (visible-extent) label box
    assert s["frames"] == 4 and s["detections"] > 5 and s["matched"] >= s["detections"] - 2
    net, perfect = s["variants"]["network"], s["variants"]["all"]
    assert net == perfect
    assert net["mean_iou3d_matched"] > 0.95
    # With ~10 moderate cars the devkit's R40 sampling caps AP near n_gt / 40 even for the labels
    # themselves as detections: compare with that cap, not with 100.
    cap = evaluate(acc.gt_frames, [[replace(o, score=1.0 - 0.01 * i) for i, o in enumerate(g) if o.type == "Car"]
                                   for g in acc.gt_frames])["Car"]["R40"]["3d@0.5"][1]
    assert cap > 10
    assert net["ap3d_0.5_r40"][1] >= cap - 10


def test_wrong_dimensions_are_blamed_on_the_dimension_head(dataset):
    """Detections whose only error is their size: substituting dimensions restores the 3D boxes,
    substituting another group does not."""
    acc = DiagnoseAccumulator(("Car",), align=False)
    for labels, stereo, left, right, truth in _frames(dataset):
        acc.add_frame(replace(truth, dimensions=truth.dimensions * np.float32(1.35)), labels, stereo, left, right)
    v = acc.summary()["variants"]
    assert v["dimensions"]["mean_iou3d_matched"] > v["network"]["mean_iou3d_matched"] + 0.2
    assert v["network"]["ap3d_0.5_r40"][1] < 1.0
    assert v["dimensions"]["ap3d_0.5_r40"][1] > 10  # see the cap in the test above
    for other in ("boxes", "keypoints", "viewpoint"):
        assert v[other]["mean_iou3d_matched"] < v["dimensions"]["mean_iou3d_matched"] - 0.2
    assert v["all"]["mean_iou3d_matched"] >= v["dimensions"]["mean_iou3d_matched"] - 0.02
    summary = acc.summary()
    table = format_summary(summary).split("Network outputs")
    assert table[0].count("\n| ") == 1 + len(VARIANTS)  # header + one row per variant
    # the output errors name the dimensions too: 35 % of each, every other head exact
    err = summary["outputs"]
    assert err["matched"] == summary["matched"] > 0
    assert err["dimensions"]["l"]["median_abs_error_m"] > 0.3 * 3.0
    assert all(px == 0 for px in err["box_edges_median_abs_error_px"].values())
    assert err["viewpoint"]["median_abs_error_rad"] < 1e-6 and err["keypoints"]["corner_right"] == 1.0


def test_a_wrong_length_is_blamed_on_the_length_not_the_width(dataset):
    acc = DiagnoseAccumulator(("Car",), align=False)
    for labels, stereo, left, right, truth in _frames(dataset):
        acc.add_frame(replace(truth, dimensions=truth.dimensions * np.float32([1.0, 1.0, 1.4])), labels, stereo, left,
                      right)
    v = acc.summary()["variants"]
    assert v["length"]["mean_iou3d_matched"] > v["network"]["mean_iou3d_matched"] + 0.1
    assert v["length"]["mean_iou3d_matched"] > 0.9
    assert v["width"]["mean_iou3d_matched"] < v["length"]["mean_iou3d_matched"] - 0.1


def test_false_positives_stay_in_every_variant(dataset):
    """An unmatched detection (here a lower-scored duplicate of a found car, whose label is taken)
    is not replaced by anything and still counts as a false positive."""
    labels, stereo, left, right, truth = next(_frames(dataset))
    shift = np.array([3, 0, 3, 0], np.float32)
    dup = replace(truth[:1], boxes_left=truth.boxes_left[:1] + shift, boxes_right=truth.boxes_right[:1] + shift,
                  scores=np.array([0.3], np.float32))
    dets = Detections(**{k: np.concatenate([getattr(truth, k), getattr(dup, k)]) for k in truth.__dataclass_fields__})
    acc = DiagnoseAccumulator(("Car",), align=False)
    acc.add_frame(dets, labels, stereo, left, right)
    assert acc.matched == len(truth)
    x1 = float(dup.boxes_left[0, 0])
    for variant in VARIANTS:
        boxes = [o.bbox for o in acc.pred_frames[variant][0]]
        assert len(boxes) == len(dets) and any(abs(b[0] - x1) < 1e-3 for b in boxes), variant


def test_output_errors_measure_each_head_against_the_truth_and_a_constant():
    n = 4
    truth = Detections(scores=np.ones(n), labels=np.ones(n, dtype=np.int64),
                       boxes_left=np.tile([100.0, 50, 200, 120], (n, 1)),
                       boxes_right=np.tile([90.0, 50, 190, 120], (n, 1)),
                       dimensions=np.array([[1.4, 1.5, 3.5], [1.5, 1.6, 3.9], [1.6, 1.7, 4.3], [1.7, 1.8, 4.7]]),
                       alpha=np.array([0.0, 1.0, -1.0, 3.0]), keypoint_u=np.array([150.0, 160, 170, np.nan]),
                       keypoint_corner=np.array([0, 1, 2, -1]), boundary_u=np.zeros((n, 2)))
    # h exact, w a constant (what a head that learnt nothing gives), l anti-correlated
    dims = truth.dimensions.copy()
    dims[:, 1] = 1.65
    dims[:, 2] = dims[::-1, 2]
    net = replace(truth, dimensions=dims, alpha=truth.alpha + np.array([0.1, -0.3, np.pi, 0.05]),
                  boxes_left=truth.boxes_left + [1.0, 0, -2, 0], keypoint_u=truth.keypoint_u + 2.0,
                  keypoint_corner=np.array([0, 3, 2, 1]))
    err = output_errors(net, truth)
    assert err["matched"] == n
    h, w, l = (err["dimensions"][k] for k in "hwl")
    assert h["median_abs_error_m"] < 1e-6 and h["correlation"] > 0.999
    assert w["correlation"] is None  # a constant output has no correlation
    assert w["median_abs_error_m"] == pytest.approx(w["constant_median_abs_error_m"], abs=1e-6)
    assert l["correlation"] < -0.999 and l["median_abs_error_m"] > l["constant_median_abs_error_m"]
    vp = err["viewpoint"]
    assert vp["within_0.2_rad"] == 0.5 and vp["flipped"] == 0.25
    edges = err["box_edges_median_abs_error_px"]
    assert edges["left x1"] == pytest.approx(1.0) and edges["left x2"] == pytest.approx(2.0) and edges["right x1"] == 0
    # the boxes the geometry gets: a model's own projected boxes, else the boxes widened by the silhouette
    sil = np.array([[0.1, 0.0, 0.1, 0.0]])
    widened = output_errors(replace(net, boxes_left=truth.boxes_left), truth, silhouette=sil)
    assert widened["box_edges_median_abs_error_px"]["left x1"] == pytest.approx(12.5)   # 100 px -> 125 px wide
    own = replace(net, projected_boxes_left=truth.boxes_left + [0.5, 0, 0, 0], projected_boxes_right=truth.boxes_right)
    own_edges = output_errors(own, truth, silhouette=sil)["box_edges_median_abs_error_px"]
    assert own_edges["left x1"] == pytest.approx(0.5) and own_edges["left x2"] == 0
    kp = err["keypoints"]
    assert kp["labelled"] == 3 and kp["corner_right"] == pytest.approx(2 / 3)
    assert kp["median_abs_u_error_px"] == pytest.approx(2.0)
    table = "\n".join(format_output_errors(err))
    assert "| dimension w |" in table and "| keypoint u (right corner: 67% of 3) | 2.00 px |" in table
    empty = output_errors(Detections.empty(), Detections.empty())
    assert empty["matched"] == 0 and empty["dimensions"]["l"]["median_abs_error_m"] is None
    assert "| dimension l | - m | - m | - |" in "\n".join(format_output_errors(empty))


def test_label_boxes_variant_substitutes_the_training_targets(dataset):
    """``label_boxes`` gives the matched detections the labels' own boxes (what the box head is
    trained on: the label box and its right box moved by the extreme corners' disparities), while
    ``boxes`` gives them the projected 3D boxes; both leave the unmatched ones alone."""
    acc = DiagnoseAccumulator(("Car",), align=False)
    frames = list(_frames(dataset))
    for labels, stereo, left, right, truth in frames:
        acc.add_frame(truth, labels, stereo, left, right)

    def on_a_label_box(variant: str) -> tuple[int, int]:
        """(result objects whose 2D box is some Car label's box, result objects)"""
        hits = total = 0
        for k, (labels, *_rest) in enumerate(frames):
            arr = labels_to_arrays(labels)
            cars = arr["bbox"][arr["type"] == "Car"]
            boxes = np.array([o.bbox for o in acc.pred_frames[variant][k]]).reshape(-1, 4)
            hits += int(np.sum(np.any(np.all(np.abs(boxes[:, None] - cars[None]) < 1e-3, axis=2), axis=1)))
            total += len(boxes)
        return hits, total

    hits, total = on_a_label_box("label_boxes")
    assert total > 5 and hits >= total - 2  # a truncated car's projected box may miss its label
    # the projected boxes are larger than the synthetic bodies' label boxes
    assert on_a_label_box("boxes")[0] < hits // 2
    # the substituted boxes are the training targets themselves (model.targets, what train uses)
    from model.targets import frame_targets

    compared = 0
    for labels, stereo, left, right, truth in frames:
        arr = labels_to_arrays(labels)
        cars = np.flatnonzero(arr["type"] == "Car")
        size = (left.shape[1], left.shape[0])
        lt = label_box_truth(arr, cars, stereo, size, truth_measurements(arr, cars, stereo, size))
        targets = frame_targets(labels, stereo, size)
        for i in range(len(cars)):
            same = np.flatnonzero(np.all(np.abs(targets["boxes_left"] - lt.boxes_left[i]) < 1e-3, axis=1))
            if same.size:
                np.testing.assert_allclose(lt.boxes_right[i], targets["boxes_right"][same[0]], atol=1e-3)
                compared += 1
    assert compared >= 5



def test_wrong_box_causes_name_the_quantity_that_is_off():
    gt = np.array([[0.0, 1.6, 20.0, 1.5, 1.6, 4.0, 0.3]] * 4)
    pred = gt.copy()
    pred[0, 2] += 2.5              # too deep: the depth alone (and the position) make it right
    pred[1, [0, 2]] += [1.2, 1.2]  # off sideways and in depth: only the position does
    pred[2, 6] += np.pi / 2        # turned across: the yaw does
    occluded = np.array([2, 1, 0, 1])  # the last box is right
    causes = wrong_box_causes(pred, gt, occluded)
    at = causes["0.5"]
    assert at["boxes"] == 4 and at["wrong"] == 3
    assert at["made_right_by"]["position"] == pytest.approx(2 / 3)
    assert at["made_right_by"]["depth"] == pytest.approx(1 / 3)
    assert at["made_right_by"]["yaw"] == pytest.approx(1 / 3)
    assert at["made_right_by"]["dimensions"] == 0 and at["made_right_by"]["length"] == 0
    assert at["occluded_wrong"] == pytest.approx(2 / 3) and at["occluded_right"] == 1.0
    assert causes["0.7"]["wrong"] == 3
    empty = wrong_box_causes(np.zeros((0, 7)), np.zeros((0, 7)), np.zeros(0))
    assert empty["0.5"]["wrong"] == 0 and empty["0.5"]["made_right_by"]["depth"] is None


def test_the_summary_says_why_wrong_boxes_are_wrong(dataset):
    """Boxes pushed 15 % too deep (the network's boxes shrunk about their centres): the table puts
    the wrong ones on the depth, not on the yaw."""
    acc = DiagnoseAccumulator(("Car",), align=False)
    for labels, stereo, left, right, truth in _frames(dataset):
        scale = lambda b: np.c_[(b[:, :2] + b[:, 2:]) / 2, (b[:, :2] + b[:, 2:]) / 2] + np.c_[  # noqa: E731
            b[:, :2] - b[:, 2:], b[:, 2:] - b[:, :2]] / 2 / 1.15
        acc.add_frame(replace(truth, boxes_left=scale(truth.boxes_left).astype(np.float32),
                              boxes_right=scale(truth.boxes_right).astype(np.float32)), labels, stereo, left, right)
    summary = acc.summary()
    at = summary["wrong_boxes"]["0.5"]
    assert at["boxes"] > 5 and at["wrong"] >= at["boxes"] // 2
    assert at["made_right_by"]["position"] >= 0.6 and at["made_right_by"]["position"] > at["made_right_by"]["yaw"]
    text = format_summary(summary)
    assert "Why the matched boxes are wrong" in text and "| depth |" in text
