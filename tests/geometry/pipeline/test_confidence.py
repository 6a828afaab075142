"""geometry.pipeline.confidence: the 3D confidence's features, its logistic fit, its JSON form, and its use
as the KITTI score."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from geometry.pipeline.confidence import (FEATURES, ConfidenceModel, confidence_features, design_matrix, fit_logistic,
                                 matched_iou3d, n_weights)
from geometry.kitti.dataset import KittiFolder
from geometry.kitti.labels import labels_to_arrays
from geometry.eval.oracle import truth_measurements
from geometry.pipeline.objects3d import estimate_objects
from geometry.kitti.records import kitti_objects, object_records
from geometry.synth.scenes import generate_dataset


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    """One synthetic frame with its perfect measurements (distinct scores) and their 3D boxes."""
    out = tmp_path_factory.mktemp("confidence_synth")
    generate_dataset(out, 1, seed=33, val_fraction=1.0, progress=False)
    folder = KittiFolder(out)
    fid = folder.split_ids("val")[0]
    labels = folder.labels(fid)
    left = folder.read_left(fid)
    stereo = folder.calib(fid).stereo
    arr = labels_to_arrays(labels)
    cars = np.flatnonzero(arr["type"] == "Car")
    size = (left.shape[1], left.shape[0])
    truth = truth_measurements(arr, cars, stereo, size)
    truth = replace(truth, scores=np.linspace(0.95, 0.6, len(truth)).astype(np.float32))
    objs = estimate_objects(truth, stereo, None, None, align=False, image_size=size)
    assert len(truth) >= 3 and objs.valid.sum() >= 3
    return {"labels": labels, "stereo": stereo, "size": size, "dets": truth, "objs": objs}


def test_features_are_finite_one_row_per_detection(frame):
    x = confidence_features(frame["dets"], frame["objs"], frame["stereo"], frame["size"])
    assert x.shape == (len(frame["dets"]), len(FEATURES)) and np.all(np.isfinite(x))
    col = {name: x[:, i] for i, name in enumerate(FEATURES)}
    np.testing.assert_array_equal(col["bias"], 1.0)
    s = frame["dets"].scores.astype(np.float64)
    np.testing.assert_allclose(col["score_logit"], np.log(s / (1 - s)), rtol=1e-6)
    np.testing.assert_allclose(col["log_depth"][frame["objs"].valid],
                               np.log(np.maximum(frame["objs"].location[frame["objs"].valid, 2], 1.0)))
    # exact measurements: the solved boxes reproject onto the boxes they were solved from, and
    # the network's length is kept (no alignment, no fit)
    valid = frame["objs"].valid
    assert np.all(col["reprojection_rms"][valid] < 0.05)
    np.testing.assert_allclose(col["length_change"][valid], 0.0, atol=1e-6)
    for name in ("aligned", "alignment_move", "alignment_cost", "alignment_pixels"):
        assert np.all(col[name] == 0), name  # no alignment ran


def test_reprojection_and_coverage_see_what_is_wrong(frame):
    dets, objs = frame["dets"], frame["objs"]
    col = FEATURES.index("reprojection_rms")
    shifted = replace(dets, boxes_left=dets.boxes_left + np.array([0, 0, 12, 0], np.float32))
    before = confidence_features(dets, objs, frame["stereo"], frame["size"])[:, col]
    after = confidence_features(shifted, objs, frame["stereo"], frame["size"])[:, col]
    assert np.all(after[objs.valid] > before[objs.valid] + 0.1)
    # a copy of detection 0 that is nearer (twice its disparity) and covers it entirely
    near = replace(dets[:1], boxes_left=dets.boxes_left[:1] + np.array([-5, -5, 5, 5], np.float32),
                   boxes_right=dets.boxes_right[:1] - np.float32((dets.boxes_left[0, 0] - dets.boxes_right[0, 0]) + 5),
                   scores=np.array([0.9], np.float32))
    both = type(dets)(**{k: np.concatenate([getattr(dets[:1], k), getattr(near, k)]) for k in dets.__dataclass_fields__})
    two = objs.take(np.array([0, 0]))
    cover = confidence_features(both, two, frame["stereo"], frame["size"])[:, FEATURES.index("covered_by_nearer")]
    assert cover[0] == pytest.approx(1.0) and cover[1] == 0.0


def test_empty_input_gives_no_rows(frame):
    none = np.zeros(0, dtype=np.int64)
    x = confidence_features(frame["dets"][none], frame["objs"].take(none), frame["stereo"], frame["size"])
    assert x.shape == (0, len(FEATURES))


def test_fit_logistic_recovers_the_weights_that_made_the_labels():
    rng = np.random.default_rng(0)
    x = np.c_[np.ones(20000), rng.normal(size=(20000, 3))]
    w_true = np.array([-0.5, 2.0, -1.0, 0.0])
    y = (rng.random(20000) < 1 / (1 + np.exp(-(x @ w_true)))).astype(float)
    w = fit_logistic(x, y)
    np.testing.assert_allclose(w, w_true, atol=0.1)
    # separable data: the regulariser keeps the weights finite
    y_sep = (x[:, 1] > 0).astype(float)
    assert np.all(np.isfinite(fit_logistic(x, y_sep)))
    with pytest.raises(ValueError):
        fit_logistic(x[:0], y[:0])


def test_model_json_round_trip_and_refusals():
    weights = tuple(float(i) / 10 for i in range(len(FEATURES)))
    model = ConfidenceModel(weights, 0.7, {"frames": 3})
    again = ConfidenceModel.from_json(model.to_json())
    assert again == model
    doc = json.loads(model.to_json())
    for bad in ({**doc, "features": doc["features"][:-1]},          # fitted with other features
                {**doc, "weights": doc["weights"][:-1]},            # one weight short
                {**doc, "weights": ["a"] * len(FEATURES)},
                {**doc, "target_iou": 1.5}, [1, 2]):
        with pytest.raises(ValueError):
            ConfidenceModel.from_json(json.dumps(bad))
    with pytest.raises(ValueError):
        ConfidenceModel.from_json("{not json")
    with pytest.raises(ValueError):
        ConfidenceModel(weights[:-1] + (float("nan"),))
    # with interactions: 153 weights, the flag travels, a linear weight list is refused for it
    paired = ConfidenceModel(tuple(np.linspace(-1, 1, n_weights(True))), 0.7, {}, interactions=True)
    assert n_weights(True) == len(FEATURES) + 136 and ConfidenceModel.from_json(paired.to_json()) == paired
    for bad in ({**doc, "interactions": True}, {**doc, "interactions": "yes"}):
        with pytest.raises(ValueError):
            ConfidenceModel.from_json(json.dumps(bad))


def test_interactions_capture_what_depends_on_two_features_together():
    rng = np.random.default_rng(1)
    n = 20000
    x = np.c_[np.ones(n), rng.normal(size=(n, len(FEATURES) - 1))]
    # a box is right when two features agree in sign: no linear score can tell that
    y = (rng.random(n) < 1 / (1 + np.exp(-3.0 * x[:, 1] * x[:, 2]))).astype(float)
    d = design_matrix(x, True)
    assert d.shape == (n, n_weights(True))
    np.testing.assert_array_equal(d[:, :len(FEATURES)], x)
    assert np.allclose(d[:, len(FEATURES) + 1], x[:, 1] * x[:, 2])  # (1, 2) follows (1, 1)
    linear = ConfidenceModel(tuple(fit_logistic(x, y)), interactions=False)
    paired = ConfidenceModel(tuple(fit_logistic(d, y, l2=1.0)), interactions=True)
    def accuracy(model):
        return float(np.mean((model.probability(x) > 0.5) == (y > 0.5)))
    assert accuracy(paired) > accuracy(linear) + 0.2
    with pytest.raises(ValueError):
        design_matrix(x[:, :-1], True)


def test_prediction_follows_the_weights(frame):
    only_score = tuple(1.0 if name == "score_logit" else 0.0 for name in FEATURES)
    p = ConfidenceModel(only_score).predict(frame["dets"], frame["objs"], frame["stereo"], frame["size"])
    np.testing.assert_allclose(p, frame["dets"].scores, rtol=1e-4)  # sigmoid(logit(s)) = s
    against = tuple(-w for w in only_score)
    q = ConfidenceModel(against).predict(frame["dets"], frame["objs"], frame["stereo"], frame["size"])
    assert np.all(np.diff(q) > 0)  # the ranking reversed


def test_kitti_lines_rank_by_the_3d_confidence_by_default_and_records_carry_it(frame):
    dets, objs = frame["dets"], frame["objs"]
    det_scores = pytest.approx(list(dets.scores[objs.valid]))
    assert [o.score for o in kitti_objects(dets, objs, ("Car",))] == det_scores
    assert [o.score for o in kitti_objects(dets, objs, ("Car",), kitti_score="3d")] == det_scores  # none: fallback
    assert all(r["score_3d"] is None for r in object_records(dets, objs, ("Car",)))
    conf = np.linspace(0.1, 0.8, len(dets))
    conf[0] = np.nan  # a row without one falls back to its detection score
    scored = replace(objs, score_3d=conf)
    assert [o.score for o in kitti_objects(dets, scored, ("Car",), kitti_score="detection")] == det_scores
    got = [o.score for o in kitti_objects(dets, scored, ("Car",), kitti_score="3d")]
    assert got == pytest.approx(list(np.where(np.isfinite(conf), conf, dets.scores)[objs.valid]))
    assert [o.score for o in kitti_objects(dets, scored, ("Car",))] == got  # the default
    records = object_records(dets, scored, ("Car",))
    assert [r["score"] for r in records] == pytest.approx(list(np.round(dets.scores[objs.valid], 4)), abs=1e-4)
    assert records[-1]["score_3d"] == pytest.approx(round(conf[-1], 4))
    with pytest.raises(ValueError, match="kitti_score"):
        kitti_objects(dets, scored, ("Car",), kitti_score="2d")


def test_matched_iou_is_one_for_exact_boxes_and_zero_for_the_unmatched(frame):
    dets, objs = frame["dets"], frame["objs"]
    iou = matched_iou3d(dets, objs, frame["labels"], ("Car",))
    assert np.all(iou[objs.valid] > 0.95)
    away = replace(dets, boxes_left=dets.boxes_left + np.float32(2000))
    assert np.all(matched_iou3d(away, objs, frame["labels"], ("Car",)) == 0)
    assert np.all(matched_iou3d(dets, objs, [], ("Car",)) == 0)
