"""The result document of a /detect: values the network may give that JSON cannot hold."""

from __future__ import annotations

import dataclasses

import numpy as np
from tests.support.error_responses import post_detect
from tests.support.service import app_client

from service.inference.detector import Detector


def test_a_non_finite_keypoint_is_null_in_a_valid_response(contract_model, scene) -> None:
    class NanBoundary(Detector):
        def run_network(self, left_in, right_in):
            dets = super().run_network(left_in, right_in)
            u = np.array(dets.boundary_u, dtype=np.float32, copy=True)
            u[:, 1] = np.nan  # the right boundary keypoint is not needed by the estimator
            return dataclasses.replace(dets, boundary_u=u)

    with app_client(contract_model, detector_factory=lambda s: NanBoundary(s.model, intra_op_threads=1)) as c:
        resp = post_detect(c, scene)
        assert resp.status_code == 200, resp.text
        objects = resp.json()["objects"]
        assert objects and all(o["keypoints"]["boundary_u"][1] is None for o in objects)
        schema = c.get("/openapi.json").json()["components"]["schemas"]["Keypoints"]
        assert any(t.get("type") == "null" for t in schema["properties"]["boundary_u"]["items"]["anyOf"])
