"""KITTI metrics: hand-computed AP cases, the ignore rules, and a line-by-line transcription of the
devkit's evaluate_object.cpp as a reference on random cluttered scenes."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geometry.calib import KITTI_P3
from geometry.errors import GeometryError
from geometry.iou3d import bev_from_box3d, bev_iou_matrix, iou2d_matrix, iou3d_matrix
from geometry.eval.kitti_eval import evaluate, format_table, load_predictions, right_boxes_from_labels
from geometry.eval.kitti_metrics import (CLASS_SPECS, average_precision, interpolate_precision, metric_keys,
                                         sample_thresholds)
from geometry.kitti.labels import KittiObject, read_labels
from tests.support import TEST_DATA

CAR_KEYS = metric_keys(CLASS_SPECS["Car"])
LOOSE_AND_STRICT = ("2d@0.7", "bev@0.7", "bev@0.5", "3d@0.7", "3d@0.5")


def car(slot: int, *, kind: str = "Car", height_px: float = 50.0, occluded: int = 0, truncated: float = 0.0,
        alpha: float = 0.0, score: float | None = None, dx: float = 0.0) -> KittiObject:
    """An object in one of 6 slots of a frame: 2D boxes 200 px apart, 3D boxes 5 m apart (l = 4
    along x since ry = 0), so objects of different slots never overlap."""
    x1 = 50.0 + 200.0 * slot
    return KittiObject(kind, truncated, occluded, alpha, (x1, 150.0, x1 + 60.0, 150.0 + height_px),
                       (1.5, 1.6, 4.0), (-12.5 + 5.0 * slot + dx, 1.6, 20.0), 0.0, score)


def far_fp(score: float, height_px: float = 50.0) -> KittiObject:
    """A Car detection that overlaps nothing (2D slot 5 is left free; 3D far away)."""
    return KittiObject("Car", -1.0, -1, 0.0, (1050.0, 150.0, 1110.0, 150.0 + height_px), (1.5, 1.6, 4.0),
                       (0.0, 1.6, 80.0), 0.0, score)


def scene(n_objects: int, per_frame: int = 5, **kw) -> list[list[KittiObject]]:
    frames, left = [], n_objects
    while left > 0:
        k = min(per_frame, left)
        frames.append([car(s, **kw) for s in range(k)])
        left -= k
    return frames


def detect(gt_frames, scores=None, **changes) -> list[list[KittiObject]]:
    """Perfect detections of every object (distinct decreasing scores unless given)."""
    out, i = [], 0
    for frame in gt_frames:
        dets = []
        for o in frame:
            s = scores[i] if scores is not None else 1.0 - 0.001 * i
            dets.append(replace(o, score=s, **changes))
            i += 1
        out.append(dets)
    return out


def r40(res, key, cls="Car"):
    return res[cls]["R40"][key]


def r11(res, key, cls="Car"):
    return res[cls]["R11"][key]


# --- AP arithmetic ------------------------------------------------------------------------------
def test_perfect_predictions_give_100_everywhere():
    gts = scene(45)  # easy objects count in all three difficulties: >= 41 each
    dets = detect(gts)
    rights = [right_boxes_from_labels(f, KITTI_P3, (1242, 375)) for f in gts]
    res = evaluate(gts, dets, pred_right_boxes=rights, gt_right_boxes=rights)
    for sampling in ("R40", "R11"):
        for key in CAR_KEYS:
            assert res["Car"][sampling][key] == pytest.approx([100.0] * 3), (sampling, key)


def test_twenty_objects_cannot_reach_100():
    # docs/EVALUATION.md, pass 1: 20 objects give 20 thresholds (slots 0..19): R40 = 19/40, R11 = 5/11.
    res = evaluate(scene(20), detect(scene(20)))
    assert r40(res, "2d@0.7") == pytest.approx([100 * 19 / 40] * 3)
    assert r11(res, "2d@0.7") == pytest.approx([100 * 5 / 11] * 3)


def test_ranked_list_with_a_false_positive_after_21_true_positives():
    # 41 objects, each detected; one false positive ranked 22nd. Slot k (recall (k+1)/41) has
    # precision 1 for k <= 20 and (k+1)/(k+2) after; interpolated (max to the right): 1 for
    # k <= 20, 41/42 for k >= 21. R40 = (20 * 1 + 20 * 41/42) / 40; R11 = (6 * 1 + 5 * 41/42) / 11.
    gts = scene(41)
    scores = [1.0 - 0.01 * i for i in range(41)]
    dets = detect(gts, scores)
    dets[-1].append(far_fp((scores[20] + scores[21]) / 2))
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7")[1] == pytest.approx(100 * (20 + 20 * 41 / 42) / 40, abs=1e-9)
    assert r11(res, "2d@0.7")[1] == pytest.approx(100 * (6 + 5 * 41 / 42) / 11, abs=1e-9)
    assert r40(res, "3d@0.7")[1] == pytest.approx(100 * (20 + 20 * 41 / 42) / 40, abs=1e-9)


def test_false_positive_on_top_and_at_the_bottom():
    gts = scene(41)
    top = detect(gts)
    top[0].append(far_fp(5.0))  # ranked first: precision (k+1)/(k+2), interpolated 41/42 everywhere
    res = evaluate(gts, top)
    assert r40(res, "2d@0.7") == pytest.approx([100 * 41 / 42] * 3, abs=1e-9)
    assert r11(res, "bev@0.5") == pytest.approx([100 * 41 / 42] * 3, abs=1e-9)
    bottom = detect(gts)
    bottom[0].append(far_fp(0.0001))  # below the lowest threshold: never counted
    assert r40(evaluate(gts, bottom), "2d@0.7") == pytest.approx([100.0] * 3)


def test_half_recall():
    # 41 objects, only the first 20 detected: 20 thresholds at precision 1, the rest 0.
    gts = scene(41)
    dets = detect(gts)
    flat = [(f, i) for f, fr in enumerate(dets) for i in range(len(fr))]
    keep = set(flat[:20])
    dets = [[d for i, d in enumerate(fr) if (f, i) in keep] for f, fr in enumerate(dets)]
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100 * 19 / 40] * 3)
    assert r11(res, "2d@0.7") == pytest.approx([100 * 5 / 11] * 3)


def test_sample_thresholds_and_interpolation_by_hand():
    # n_gt = 80, 80 TPs: thresholds where the recall (i+1)/80 is nearest to k/40: every other score.
    scores = np.linspace(1.0, 0.2, 80)
    thr = sample_thresholds(scores, 80)
    assert thr.size == 41
    np.testing.assert_allclose(thr, scores[np.r_[0, np.arange(1, 80, 2)]])
    assert sample_thresholds(np.array([0.5, 0.9]), 0).size == 0
    curve = np.zeros(41)
    curve[[0, 3, 10]] = [0.5, 0.8, 0.6]
    np.testing.assert_allclose(interpolate_precision(curve)[:12], [0.8] * 4 + [0.6] * 7 + [0.0])
    assert average_precision(np.ones(41), "R11") == pytest.approx(100.0)
    flat = np.r_[1.0, np.zeros(40)]  # slot 0 only: R11 1/11, R40 0
    assert average_precision(flat, "R11") == pytest.approx(100 / 11)
    assert average_precision(flat, "R40") == 0.0


# --- ignore rules ---------------------------------------------------------------------------------
def test_detection_matched_to_a_van_is_neither_tp_nor_fp():
    gts = scene(41)
    dets = detect(gts)
    gts[0].append(car(5, kind="Van"))
    dets[0].append(replace(car(5), score=5.0))  # top-ranked Car detection on the Van
    res = evaluate(gts, dets)
    for key in LOOSE_AND_STRICT:
        assert r40(res, key) == pytest.approx([100.0] * 3), key
    # Control: on a Truck (not Car's neighbour class) the same detection is a false positive.
    gts[0][-1] = car(5, kind="Truck")
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100 * 41 / 42] * 3, abs=1e-9)


def test_van_ground_truth_does_not_count_as_missed():
    gts = scene(41)
    dets = detect(gts)
    gts[1].append(car(5, kind="Van"))  # undetected Van: not in the recall denominator
    assert r40(evaluate(gts, dets), "3d@0.7") == pytest.approx([100.0] * 3)


def test_min_height_of_detections():
    # A 39 px false positive is ignored on Easy (min 40 px) and counted on Moderate/Hard (25 px).
    gts = scene(41)
    dets = detect(gts)
    dets[0].append(far_fp(5.0, height_px=39.0))
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100.0, 100 * 41 / 42, 100 * 41 / 42], abs=1e-9)
    # 39.9 px: the devkit truncates the height to an integer first; still under 40.
    dets[0][-1] = far_fp(5.0, height_px=39.9)
    assert r40(evaluate(gts, dets), "2d@0.7")[0] == pytest.approx(100.0)


def test_ground_truth_exactly_at_min_height_counts():
    # C++ devkit: ignored if height < 40 (the Python port uses <= and would report 0 on Easy).
    gts = scene(41, height_px=40.0)
    res = evaluate(gts, detect(gts))
    assert r40(res, "2d@0.7") == pytest.approx([100.0] * 3)
    gts = scene(41, height_px=39.5)
    res = evaluate(gts, detect(gts))
    assert r40(res, "2d@0.7") == pytest.approx([0.0, 100.0, 100.0])


def test_difficulty_filters():
    # 45 easy cars (detected) + 45 occluded = 1 cars (missed). Easy: 100. Moderate/Hard: n_gt = 90,
    # recall at most 0.5, 21 thresholds (slots 0..20) at precision 1: R40 = 20/40, R11 = 6/11.
    easy = scene(45)
    occluded = scene(45, occluded=1)
    gts = easy + occluded
    dets = detect(easy) + [[] for _ in occluded]
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100.0, 50.0, 50.0])
    assert r11(res, "2d@0.7") == pytest.approx([100.0, 100 * 6 / 11, 100 * 6 / 11])
    # Truncation 0.4: only Hard (max 0.5).
    trunc = scene(45, truncated=0.4)
    res = evaluate(easy + trunc, detect(easy) + detect(trunc))
    assert r40(res, "3d@0.7") == pytest.approx([100.0] * 3)  # detected but out of level: ignored
    res = evaluate(easy + trunc, detect(easy) + [[] for _ in trunc])
    assert r40(res, "3d@0.7") == pytest.approx([100.0, 100.0, 50.0])


def test_dontcare_absorbs_detections_in_2d_only():
    gts = scene(41)
    dets = detect(gts)
    dc = KittiObject("DontCare", -1.0, -1, -10.0, (1000.0, 100.0, 1200.0, 300.0), (-1.0, -1.0, -1.0),
                     (-1000.0, -1000.0, -1000.0), -10.0)
    gts[0].append(dc)
    dets[0].append(far_fp(5.0))  # inside the DontCare region in the image; its 3D box is elsewhere
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100.0] * 3)
    assert r40(res, "bev@0.5") == pytest.approx([100 * 41 / 42] * 3, abs=1e-9)
    assert r40(res, "3d@0.7") == pytest.approx([100 * 41 / 42] * 3, abs=1e-9)


def test_shifted_detections_pass_only_the_loose_threshold():
    # Every detection moved 1 m along its length: BEV and 3D IoU = 4.8 / 8 = 0.6 exactly.
    gts = scene(45)
    dets = detect(gts)
    dets = [[replace(d, location=(d.location[0] + 1.0, *d.location[1:])) for d in fr] for fr in dets]
    iou = iou3d_matrix(np.array([[*gts[0][0].location, *gts[0][0].dimensions, 0.0]]),
                       np.array([[*dets[0][0].location, *dets[0][0].dimensions, 0.0]]))
    assert iou[0, 0] == pytest.approx(0.6)
    res = evaluate(gts, dets)
    assert r40(res, "2d@0.7") == pytest.approx([100.0] * 3)
    for key in ("bev@0.5", "3d@0.5"):
        assert r40(res, key) == pytest.approx([100.0] * 3), key
    for key in ("bev@0.7", "3d@0.7"):
        assert r40(res, key) == pytest.approx([0.0] * 3), key


def test_aos():
    gts = scene(45)
    res = evaluate(gts, detect(gts, alpha=math.pi / 2))  # similarity (1 + cos 90deg) / 2 = 0.5
    assert r40(res, "aos") == pytest.approx([50.0] * 3)
    assert r40(res, "2d@0.7") == pytest.approx([100.0] * 3)
    res = evaluate(gts, detect(gts, alpha=math.pi))
    assert r11(res, "aos") == pytest.approx([0.0] * 3, abs=1e-12)
    dets = detect(gts)
    dets[3][0] = replace(dets[3][0], alpha=-10.0)  # the devkit's "no orientation" marker
    res = evaluate(gts, dets)
    assert res["Car"]["R40"]["aos"] is None and res["Car"]["R11"]["aos"] is None


def test_stereo_ap_needs_the_right_box():
    gts = scene(45)
    rights = [right_boxes_from_labels(f, KITTI_P3, (1242, 375)) for f in gts]
    dets = detect(gts)
    res = evaluate(gts, dets, pred_right_boxes=rights, calibs=[KITTI_P3] * len(gts),
                   image_sizes=[(1242, 375)] * len(gts))
    assert r40(res, "stereo2d@0.7") == pytest.approx([100.0] * 3)
    shifted = [r + [40.0, 0.0, 40.0, 0.0] for r in rights]  # right IoU < 0.7, left boxes perfect
    res = evaluate(gts, dets, pred_right_boxes=shifted, gt_right_boxes=rights)
    assert r40(res, "stereo2d@0.7") == pytest.approx([0.0] * 3)
    assert r40(res, "2d@0.7") == pytest.approx([100.0] * 3)
    assert evaluate(gts, dets)["Car"]["R40"]["stereo2d@0.7"] is None
    # A frame with detections but no right boxes: no stereo AP at all.
    partial = list(rights)
    partial[0] = None
    assert evaluate(gts, dets, pred_right_boxes=partial, gt_right_boxes=rights)["Car"]["R40"]["stereo2d@0.7"] is None
    with pytest.raises(GeometryError):
        evaluate(gts, dets, pred_right_boxes=rights)  # no GT right boxes and no calibs


def test_right_boxes_from_labels_project_with_p3():
    obj = car(2)
    box = right_boxes_from_labels([obj], KITTI_P3, None)[0]
    from geometry.boxes3d import corners_from_boxes
    c = corners_from_boxes(np.array([obj.location]), np.array([obj.dimensions]), np.array([0.0]))[0]
    uvw = c @ KITTI_P3[:, :3].T + KITTI_P3[:, 3]
    uv = uvw[:, :2] / uvw[:, 2:]
    np.testing.assert_allclose(box, [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    clipped = right_boxes_from_labels([replace(obj, location=(-9.0, 1.6, 8.0))], KITTI_P3, (1242, 375))[0]
    assert clipped[0] == 0.0 and clipped[2] <= 1241.0


def test_bad_input():
    gts = scene(5)
    with pytest.raises(GeometryError):
        evaluate(gts, detect(gts)[:-1] if len(gts) > 1 else [])
    with pytest.raises(GeometryError):
        evaluate(gts, [[replace(o, score=None) for o in f] for f in gts])
    with pytest.raises(GeometryError):
        evaluate(gts, detect(gts), classes=("Truck",))


def test_other_classes_and_table():
    gts = [[car(s, kind="Pedestrian") for s in range(5)] for _ in range(9)]
    res = evaluate(gts, detect(gts), classes=("Car", "Pedestrian"))
    assert set(res) == {"Car", "Pedestrian"}
    assert res["Pedestrian"]["R40"]["3d@0.25"] == pytest.approx([100.0] * 3)
    assert res["Car"]["R40"]["3d@0.7"] == [0.0, 0.0, 0.0]  # no Car at all
    text = format_table(res)
    assert "AP_3d (IoU=0.25)" in text and "Easy" in text and "Mode" in text and "Hard" in text


# --- reference: evaluate_object.cpp transcribed loop by loop ------------------------------------
MIN_HEIGHT, MAX_OCC, MAX_TRUNC = (40, 25, 25), (0, 1, 2), (0.15, 0.3, 0.5)
NO_DETECTION = -10000000


def ref_clean_data(cls, gt, det, difficulty):
    ignored_gt, dc, ignored_det, n_gt = [], [], [], 0
    for g in gt:
        height = g.bbox[3] - g.bbox[1]
        if g.type.lower() == cls.lower():
            valid_class = 1
        elif cls.lower() == "pedestrian" and g.type.lower() == "person_sitting":
            valid_class = 0
        elif cls.lower() == "car" and g.type.lower() == "van":
            valid_class = 0
        else:
            valid_class = -1
        ignore = (g.occluded > MAX_OCC[difficulty] or g.truncated > MAX_TRUNC[difficulty]
                  or height < MIN_HEIGHT[difficulty])
        if valid_class == 1 and not ignore:
            ignored_gt.append(0)
            n_gt += 1
        elif valid_class == 0 or (ignore and valid_class == 1):
            ignored_gt.append(1)
        else:
            ignored_gt.append(-1)
    for i, g in enumerate(gt):
        if g.type.lower() == "dontcare":
            dc.append(i)
    for d in det:
        valid_class = 1 if d.type.lower() == cls.lower() else -1
        height = int(abs(d.bbox[1] - d.bbox[3]))
        if height < MIN_HEIGHT[difficulty]:
            ignored_det.append(1)
        elif valid_class == 1:
            ignored_det.append(0)
        else:
            ignored_det.append(-1)
    return ignored_gt, dc, ignored_det, n_gt


def ref_compute_statistics(gt, det, dc, ignored_gt, ignored_det, compute_fp, ov, ov_dc, min_overlap,
                           compute_aos=False, thresh=0.0):
    """ov[j][i]: overlap of detection j with ground truth i; ov_dc[j][k]: with DontCare k (crit 0)."""
    tp = fp = fn = 0
    similarity = 0.0
    v, delta = [], []
    assigned = [False] * len(det)
    ignored_threshold = [False] * len(det)
    if compute_fp:
        for i in range(len(det)):
            if det[i].score < thresh:
                ignored_threshold[i] = True
    for i in range(len(gt)):
        if ignored_gt[i] == -1:
            continue
        det_idx, valid_detection, max_overlap, assigned_ignored_det = -1, NO_DETECTION, 0.0, False
        for j in range(len(det)):
            if ignored_det[j] == -1 or assigned[j] or ignored_threshold[j]:
                continue
            overlap = ov[j][i]
            if not compute_fp and overlap > min_overlap and det[j].score > valid_detection:
                det_idx, valid_detection = j, det[j].score
            elif (compute_fp and overlap > min_overlap and (overlap > max_overlap or assigned_ignored_det)
                  and ignored_det[j] == 0):
                max_overlap, det_idx, valid_detection, assigned_ignored_det = overlap, j, 1, False
            elif compute_fp and overlap > min_overlap and valid_detection == NO_DETECTION and ignored_det[j] == 1:
                det_idx, valid_detection, assigned_ignored_det = j, 1, True
        if valid_detection == NO_DETECTION and ignored_gt[i] == 0:
            fn += 1
        elif valid_detection != NO_DETECTION and (ignored_gt[i] == 1 or ignored_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid_detection != NO_DETECTION:
            tp += 1
            v.append(det[det_idx].score)
            if compute_aos:
                delta.append(gt[i].alpha - det[det_idx].alpha)
            assigned[det_idx] = True
    if compute_fp:
        for i in range(len(det)):
            if not (assigned[i] or ignored_det[i] == -1 or ignored_det[i] == 1 or ignored_threshold[i]):
                fp += 1
        nstuff = 0
        for k in range(len(dc)):
            for j in range(len(det)):
                if assigned[j] or ignored_det[j] in (-1, 1) or ignored_threshold[j]:
                    continue
                if ov_dc[j][k] > min_overlap:
                    assigned[j] = True
                    nstuff += 1
        fp -= nstuff
        if compute_aos:
            tmp = [0.0] * fp + [(1.0 + math.cos(d)) / 2.0 for d in delta]
            similarity = sum(tmp) if (tp > 0 or fp > 0) else -1
    return tp, fp, fn, similarity, v


def ref_get_thresholds(v, n_gt):
    v = sorted(v, reverse=True)
    t, current_recall = [], 0.0
    for i in range(len(v)):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < len(v) - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < len(v) - 1:
            continue
        t.append(v[i])
        current_recall += 1.0 / (41 - 1.0)
    return t


def ref_eval_class(cls, gt_frames, det_frames, ovs, ov_dcs, min_overlap, difficulty, compute_aos):
    n_gt, v, cleaned = 0, [], []
    for f in range(len(gt_frames)):
        i_gt, dc, i_det, n = ref_clean_data(cls, gt_frames[f], det_frames[f], difficulty)
        n_gt += n
        cleaned.append((i_gt, dc, i_det))
        v += ref_compute_statistics(gt_frames[f], det_frames[f], dc, i_gt, i_det, False, ovs[f], ov_dcs[f],
                                    min_overlap)[4]
    thresholds = ref_get_thresholds(v, n_gt) if n_gt else []
    pr = [[0, 0, 0, 0.0] for _ in thresholds]
    for f in range(len(gt_frames)):
        i_gt, dc, i_det = cleaned[f]
        for t, thr in enumerate(thresholds):
            tp, fp, fn, sim, _ = ref_compute_statistics(gt_frames[f], det_frames[f], dc, i_gt, i_det, True,
                                                        ovs[f], ov_dcs[f], min_overlap, compute_aos, thr)
            pr[t][0] += tp
            pr[t][1] += fp
            if sim != -1:
                pr[t][3] += sim
    precision, aos = [0.0] * 41, [0.0] * 41
    for i in range(len(thresholds)):
        # (tp + fp = 0 would be 0/0 in the devkit; both implementations report 0 there)
        den = pr[i][0] + pr[i][1]
        precision[i] = pr[i][0] / den if den else 0.0
        aos[i] = pr[i][3] / den if den else 0.0
    for i in range(len(thresholds)):
        precision[i] = max(precision[i:])
        aos[i] = max(aos[i:])
    ap = lambda p: {"R11": sum(p[0::4]) / 11 * 100, "R40": sum(p[1:]) / 40 * 100}  # noqa: E731
    return ap(precision), ap(aos)


def random_scene(rng, n_frames):
    gts_all, dets_all, gt_right, det_right = [], [], [], []
    for _ in range(n_frames):
        gts, dets, grb, drb = [], [], [], []
        for _ in range(int(rng.integers(0, 8))):
            kind = rng.choice(["Car"] * 6 + ["Van", "Pedestrian", "DontCare", "Truck"])
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 250)
            h = float(rng.choice([rng.uniform(15, 90), 40.0, 25.0]))
            box = (x1, y1, x1 + rng.uniform(20, 150), y1 + h)
            loc = (rng.uniform(-10, 10), rng.uniform(1.4, 1.8), rng.uniform(5, 40))
            dims = (rng.uniform(1.3, 1.7), rng.uniform(1.5, 1.8), rng.uniform(3.5, 4.5))
            ry = rng.uniform(-np.pi, np.pi)
            if kind == "DontCare":
                gts.append(KittiObject("DontCare", -1.0, -1, -10.0, box, (-1.0, -1.0, -1.0),
                                       (-1000.0, -1000.0, -1000.0), -10.0))
                grb.append((0.0, 0.0, 0.0, 0.0))
                continue
            o = KittiObject(str(kind), float(rng.choice([0.0, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6])),
                            int(rng.choice([0, 0, 1, 2, 3])), rng.uniform(-np.pi, np.pi), box, dims, loc, ry)
            gts.append(o)
            disp = rng.uniform(10, 60)
            grb.append((box[0] - disp, box[1], box[2] - disp, box[3]))
            for _copy in range(int(rng.choice([0, 1, 1, 1, 2]))):  # missed, detected, duplicated
                jb = np.array(box) + rng.normal(0, 2, 4)
                dets.append(KittiObject(str(rng.choice(["Car"] * 8 + ["Pedestrian"])), -1.0, -1,
                                        o.alpha + rng.normal(0, 0.5), tuple(jb),
                                        tuple(np.array(dims) * rng.uniform(0.9, 1.1, 3)),
                                        tuple(np.array(loc) + rng.normal(0, [0.1, 0.05, 0.3])),
                                        ry + rng.normal(0, 0.2), float(np.round(rng.uniform(0, 1), 1))))
                drb.append(tuple(np.array(grb[-1]) + rng.normal(0, 2, 4)))
        for _ in range(int(rng.integers(0, 3))):  # false positives, some short
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 250)
            h = rng.uniform(10, 80)
            dets.append(KittiObject("Car", -1.0, -1, 0.3, (x1, y1, x1 + 50, y1 + h), (1.5, 1.6, 4.0),
                                    (rng.uniform(-10, 10), 1.6, rng.uniform(5, 40)), 0.0,
                                    float(np.round(rng.uniform(0, 1), 1))))
            drb.append((x1 - 20, y1, x1 + 30, y1 + h))
        gts_all.append(gts)
        dets_all.append(dets)
        gt_right.append(np.array(grb, dtype=float).reshape(-1, 4))
        det_right.append(np.array(drb, dtype=float).reshape(-1, 4))
    return gts_all, dets_all, gt_right, det_right


def _box3d(objs):
    return np.array([[*o.location, *o.dimensions, o.rotation_y] for o in objs], dtype=float).reshape(-1, 7)


def _bbox(objs):
    return np.array([o.bbox for o in objs], dtype=float).reshape(-1, 4)


def test_matches_a_transcription_of_the_devkit_on_random_scenes():
    rng = np.random.default_rng(3)
    gts, dets, gt_right, det_right = random_scene(rng, 150)
    res = evaluate(gts, dets, pred_right_boxes=det_right, gt_right_boxes=gt_right)
    overlap_fns = {
        "2d": lambda d, g, gr, dr, c: iou2d_matrix(_bbox(d), _bbox(g), c),
        "bev": lambda d, g, gr, dr, c: bev_iou_matrix(bev_from_box3d(_box3d(d)), bev_from_box3d(_box3d(g)), c),
        "3d": lambda d, g, gr, dr, c: iou3d_matrix(_box3d(d), _box3d(g), c),
        "stereo2d": lambda d, g, gr, dr, c: (np.minimum(iou2d_matrix(_bbox(d), _bbox(g)), iou2d_matrix(dr, gr))
                                             if c == -1 else iou2d_matrix(_bbox(d), _bbox(g), 0)),
    }
    n_valid = 0
    for key in CAR_KEYS:
        if key == "aos":
            continue
        kind, thr = key.split("@")
        ovs, ov_dcs = [], []  # per frame: (dets, gts) and (dets, DontCares in file order)
        for f in range(len(gts)):
            dcs = [g for g in gts[f] if g.type == "DontCare"]
            ovs.append(overlap_fns[kind](dets[f], gts[f], gt_right[f], det_right[f], -1))
            ov_dcs.append(overlap_fns[kind](dets[f], dcs, None, det_right[f], 0))
        for d in range(3):
            ref_ap, ref_aos = ref_eval_class("Car", gts, dets, ovs, ov_dcs, float(thr), d, kind == "2d")
            for s in ("R40", "R11"):
                assert res["Car"][s][key][d] == pytest.approx(ref_ap[s], abs=1e-9), (key, d, s)
                if kind == "2d":
                    assert res["Car"][s]["aos"][d] == pytest.approx(ref_aos[s], abs=1e-9), (d, s)
            n_valid += ref_ap["R40"] > 5.0
    assert n_valid >= 10  # not degenerate: most (metric, difficulty) pairs have a non-trivial AP


def test_no_frames_and_no_detections():
    res = evaluate([], [])
    assert res["Car"]["R40"]["2d@0.7"] == [0.0, 0.0, 0.0]
    gts = scene(45)
    res = evaluate(gts, [[] for _ in gts])
    assert all(res["Car"]["R11"][k] == [0.0, 0.0, 0.0] for k in LOOSE_AND_STRICT)


# --- the C++ devkit on a committed fixture (tests/data/geometry/kitti_devkit/README.md) ---------------
DEVKIT = TEST_DATA / "geometry" / "kitti_devkit"
# devkit output file (build, class, metric) -> our key; iou_0.7 is the devkit as released, iou_0.5 the
# build with the loose thresholds (only its BEV and 3D files)
DEVKIT_FILES = {
    ("iou_0.7", "Car"): {"detection": "2d@0.7", "orientation": "aos", "detection_ground": "bev@0.7",
                         "detection_3d": "3d@0.7"},
    ("iou_0.7", "Pedestrian"): {"detection": "2d@0.5", "orientation": "aos", "detection_ground": "bev@0.5",
                                "detection_3d": "3d@0.5"},
    ("iou_0.5", "Car"): {"detection_ground": "bev@0.5", "detection_3d": "3d@0.5"},
    ("iou_0.5", "Pedestrian"): {"detection_ground": "bev@0.25", "detection_3d": "3d@0.25"},
}


def _devkit_reference() -> dict:
    ref: dict = {}
    for (build, cls), files in DEVKIT_FILES.items():
        for stem, key in files.items():
            text = (DEVKIT / "output" / build / f"stats_{cls.lower()}_{stem}.txt").read_text()
            rows = np.array([[float(v) for v in line.split()] for line in text.splitlines()])
            assert rows.shape == (3, 41), (build, cls, stem)
            ref.setdefault(cls, {}).setdefault("R40", {})[key] = 100.0 * rows[:, 1:].mean(axis=1)
            ref[cls].setdefault("R11", {})[key] = 100.0 * rows[:, 0::4].mean(axis=1)
    return ref


def _fixture_frames():
    ids = sorted(p.stem for p in (DEVKIT / "label_2").glob("*.txt"))
    assert len(ids) == 20
    gt = [read_labels(DEVKIT / "label_2" / f"{i}.txt") for i in ids]
    preds, _ = load_predictions(DEVKIT / "results", ids)
    return gt, preds


def _worst_difference(ours: dict, ref: dict) -> tuple[float, str]:
    worst, where = 0.0, ""
    for cls, by_sampling in ref.items():
        for sampling, by_key in by_sampling.items():
            for key, expected in by_key.items():
                diff = float(np.max(np.abs(np.asarray(ours[cls][sampling][key]) - expected)))
                if diff > worst:
                    worst, where = diff, f"{cls} {sampling} {key}: {ours[cls][sampling][key]} vs {expected}"
    return worst, where


def test_matches_the_cpp_devkit_on_the_fixture():
    gt, preds = _fixture_frames()
    kinds = {o.type for frame in gt for o in frame}
    assert {"Car", "Van", "Pedestrian", "Person_sitting", "DontCare"} <= kinds
    assert {o.occluded for frame in gt for o in frame} >= {0, 1, 2, 3}
    ref = _devkit_reference()
    # not a degenerate fixture: every metric has a non-zero AP in some difficulty
    assert all(v.max() > 1.0 for c in ref.values() for s in c.values() for v in s.values())
    ours = evaluate(gt, preds, classes=("Car", "Pedestrian"))
    worst, where = _worst_difference(ours, ref)
    assert worst < 1e-4, where
    # and the comparison can fail: without the best-scoring Car detection the figures move by far more
    _, frame, index = max((d.score, f, i) for f, dets in enumerate(preds) for i, d in enumerate(dets)
                          if d.type == "Car")
    changed = [list(d) for d in preds]
    del changed[frame][index]
    assert _worst_difference(evaluate(gt, changed, classes=("Car", "Pedestrian")), ref)[0] > 1e-2
