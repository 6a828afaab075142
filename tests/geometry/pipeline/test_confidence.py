"""geometry.pipeline.confidence: the 3D confidence's features, its JSON form, its prediction and its
use as the KITTI score (its fit: tests/geometry/eval/test_confidence_fit.py)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from geometry.kitti.records import kitti_objects, object_records
from geometry.pipeline.confidence import FEATURES, ConfidenceModel, confidence_features, n_weights
from tests.support.truth_frame import truth_frame


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return truth_frame(tmp_path_factory.mktemp("confidence_synth"))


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
