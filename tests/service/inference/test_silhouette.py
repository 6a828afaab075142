"""The model's box silhouette (ONNX metadata) reaches the geometry of the service, is reported by
/v1/model and is checked when the model loads."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from tests.support.service import app_client

from service.inference.backends.base import ModelError
from service.inference.detector import Detector

SILHOUETTE = [0.1, 0.0, 0.1, 0.0]


def _with_silhouette(src, dst, value) -> str:
    model = onnx.load(str(src))
    model.metadata_props.add(key="stereo_rcnn.box_silhouette", value=json.dumps(value))
    onnx.save(model, str(dst))
    return dst


@pytest.fixture(scope="module")
def silhouette_model(contract_model, tmp_path_factory):
    return _with_silhouette(contract_model, tmp_path_factory.mktemp("sil") / "sil.onnx", {"Car": SILHOUETTE})


def test_the_silhouette_moves_the_coarse_box_closer_by_the_width_it_adds(contract_model, silhouette_model, scene):
    """The contract graph detects the drawn boxes; with 10 % of the projected width added on each
    side a box looks 1 / 0.8 as wide while its edges' disparities stay: the estimator's least
    squares puts it between the two (measured 0.93-0.96 of the plain depth)."""
    plain = Detector(contract_model, intra_op_threads=1)
    wider = Detector(silhouette_model, intra_op_threads=1)
    assert plain.silhouette is None
    np.testing.assert_allclose(wider.silhouette, [SILHOUETTE])
    z = {}
    for name, det in (("plain", plain), ("wider", wider)):
        res = det.detect(scene["left"], scene["right"], scene["stereo"], align=False)
        assert res.objects.valid.sum() == len(scene["drawn"]) >= 2
        z[name] = np.sort(res.objects.location[res.objects.valid, 2])
        # the reported 2D boxes stay the network's (label-style) boxes
        assert np.all(res.detections.boxes_left[:, 0] >= 0)
    ratio = z["wider"] / z["plain"]
    assert np.all((ratio > 0.8) & (ratio < 0.98)), ratio


def test_v1_model_reports_the_silhouette(silhouette_model, contract_model):
    with app_client(silhouette_model) as c:
        assert c.get("/v1/model").json()["box_silhouette"] == {"Car": SILHOUETTE}
    with app_client(contract_model) as c:
        assert c.get("/v1/model").json()["box_silhouette"] is None


@pytest.mark.parametrize("value", [{"Car": [0.5, 0, 0, 0]}, {"Car": [0.1, 0.1]}, {"Truck": SILHOUETTE}, [1, 2]])
def test_an_unusable_silhouette_fails_at_load_naming_it(contract_model, tmp_path, value):
    bad = _with_silhouette(contract_model, tmp_path / "bad.onnx", value)
    with pytest.raises(ModelError, match="box_silhouette"):
        Detector(bad, intra_op_threads=1)
