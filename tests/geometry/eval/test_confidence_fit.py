"""geometry.eval.confidence_fit: the 3D confidence's fitting half (the logistic regression, the 3D IoU
of each box with the label it matches, the ROC AUC that reports the fit)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geometry.eval.confidence_fit import auc, fit_logistic, matched_iou3d
from geometry.pipeline.confidence import FEATURES, ConfidenceModel, design_matrix, n_weights
from tests.support.truth_frame import truth_frame


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return truth_frame(tmp_path_factory.mktemp("confidence_fit_synth"))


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


def test_matched_iou_is_one_for_exact_boxes_and_zero_for_the_unmatched(frame):
    dets, objs = frame["dets"], frame["objs"]
    iou = matched_iou3d(dets, objs, frame["labels"], ("Car",))
    assert np.all(iou[objs.valid] > 0.95)
    away = replace(dets, boxes_left=dets.boxes_left + np.float32(2000))
    assert np.all(matched_iou3d(away, objs, frame["labels"], ("Car",)) == 0)
    assert np.all(matched_iou3d(dets, objs, [], ("Car",)) == 0)


def test_auc_is_the_chance_a_positive_outranks_a_negative():
    positive = np.array([True, True, False, False])
    assert auc(np.array([0.9, 0.8, 0.2, 0.1]), positive) == 1.0
    assert auc(np.array([0.1, 0.2, 0.8, 0.9]), positive) == 0.0
    assert auc(np.array([0.9, 0.1, 0.5, 0.3]), positive) == 0.5  # 2 of the 4 positive-negative pairs
    assert np.isnan(auc(np.array([0.5, 0.4]), np.array([True, True])))  # no negative: undefined
