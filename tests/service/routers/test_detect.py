"""POST /detect on the contract model: the JSON contract, pixel mapping, formats and query options."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from tests.support.service import SCENE_OBJECTS, app_client, detect_files, encode_jpeg, encode_png
from tests.support.contract_model import DIMENSIONS_HWL

from geometry.kitti.labels import parse_labels
from service.schemas import DetectResponse

RESIZE_TOL_PX = 2.5  # the contract model sees a 0.5x image: box edges are known to 2 px, plus rounding


def _post(client, scene, params=None, **kw):
    files = detect_files(kw.pop("left", scene["left_png"]), kw.pop("right", scene["right_png"]),
                         kw.pop("calib", scene["calib"]), **kw)
    return client.post("/detect", files=files, params=params or {})


def test_detect_json_contract(client, scene) -> None:
    resp = _post(client, scene)
    assert resp.status_code == 200, resp.text
    body = resp.json()
    DetectResponse.model_validate(body)  # every field of the result document (docs/SERVICE.md), with its type
    assert set(body) == {"objects", "uncertain", "thresholds", "frame", "rectified", "dropped", "image", "model",
                         "timing_ms"}
    assert body["frame"] == "rect" and body["rectified"] is None
    assert body["dropped"] == []
    assert body["image"] == {"width": scene["left"].shape[1], "height": scene["left"].shape[0]}
    assert body["model"] == {"name": "contract", "version": "0.0.1", "preset": "contract"}
    assert set(body["timing_ms"]) >= {"receive", "decode", "preprocess", "network", "estimate", "align", "total"}
    assert body["timing_ms"]["total"] >= body["timing_ms"]["network"] > 0
    assert body["timing_ms"]["receive"] > 0  # upload + multipart parsing, before the handler's total
    assert len(body["objects"]) == 2
    obj = body["objects"][0]
    assert obj["class"] == "Car" and len(obj["corners"]) == 8 and obj["aligned"] is True


def test_v1_detect_is_the_same_endpoint(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    plain, v1 = client.post("/detect", files=files), client.post("/v1/detect", files=files)
    assert plain.status_code == v1.status_code == 200
    assert v1.json()["objects"] == plain.json()["objects"]
    assert client.post("/v1/detect", files=files, params={"format": "kitti"}).text == \
        client.post("/detect", files=files, params={"format": "kitti"}).text
    refused = client.post("/v1/detect", content=b"x", headers={"content-type": "text/plain"})
    assert refused.status_code == 415 and refused.json()["error"]["code"] == "unsupported_media_type"
    paths = client.get("/openapi.json").json()["paths"]
    assert "/detect" in paths and "/v1/detect" in paths


def test_boxes_are_mapped_back_to_the_submitted_pixels(client, scene) -> None:
    """The network sees a 0.5x padded image; boxes come back in the submitted image's pixels."""
    objects = sorted(_post(client, scene).json()["objects"], key=lambda o: o["box_left"][0])
    drawn = sorted(scene["drawn"], key=lambda d: d["box_left"][0])
    assert len(objects) == len(drawn) == 2
    for obj, ref in zip(objects, drawn):
        np.testing.assert_allclose(obj["box_left"], ref["box_left"], atol=RESIZE_TOL_PX)
        np.testing.assert_allclose(obj["box_right"], ref["box_right"], atol=RESIZE_TOL_PX)
        np.testing.assert_allclose(obj["keypoints"]["boundary_u"], [ref["box_left"][0], ref["box_left"][2]],
                                   atol=RESIZE_TOL_PX)
        assert obj["score"] == pytest.approx(ref["score"], abs=0.02)


def test_served_depth_is_the_depth_the_scene_was_drawn_at(client, scene) -> None:
    """Each toy object is a fronto-parallel w x h face drawn at depth z (conftest.SCENE_OBJECTS);
    the served box (length l of the contract model) has that face as its near side, so its bottom
    centre is at z + l / 2. Tolerance: what 1 px of disparity means at that depth, z^2 / (f b)."""
    objects = sorted(_post(client, scene).json()["objects"], key=lambda o: o["box_left"][0])
    truth = sorted(SCENE_OBJECTS, key=lambda o: o["x"])
    assert len(objects) == len(truth) == 2
    st = scene["stereo"]
    for obj, ref in zip(objects, truth):
        z_face = ref["z"]
        tol = z_face ** 2 / (st.fx * st.baseline_m)
        assert obj["aligned"]
        assert abs(obj["location"][2] - (z_face + DIMENSIONS_HWL[2] / 2)) <= tol, (obj["location"], ref, tol)
        assert abs(obj["location"][1] - 1.65) <= 0.1  # standing on the ground it was drawn on


def test_a_graph_without_keypoint_scores_is_served_ungated(contract_model_no_score, scene) -> None:
    """A model exported before the keypoint_score output: served, same objects, no gating."""
    with app_client(contract_model_no_score) as c:
        doc = c.get("/v1/model").json()
        assert doc["keypoint_gating"] is False and "keypoint_score" not in doc["outputs"]
        objects = _post(c, scene).json()["objects"]
    assert len(objects) == 2


def test_align_false_skips_alignment(client, scene) -> None:
    aligned = _post(client, scene).json()
    coarse = _post(client, scene, params={"align": "false"}).json()
    assert len(aligned["objects"]) == len(coarse["objects"]) == 2
    assert all(o["aligned"] for o in aligned["objects"])
    assert not any(o["aligned"] for o in coarse["objects"])
    for o in coarse["objects"]:
        assert o["location"][2] == pytest.approx(o["depth_coarse"], abs=1e-3)
    assert [o["depth_coarse"] for o in coarse["objects"]] == [o["depth_coarse"] for o in aligned["objects"]]


def test_score_threshold_filters(client, scene) -> None:
    scores = sorted(o["score"] for o in _post(client, scene).json()["objects"])
    assert len(scores) == 2 and scores[0] < scores[1]
    cut = (scores[0] + scores[1]) / 2
    kept = _post(client, scene, params={"score_threshold": cut}).json()["objects"]
    assert [o["score"] for o in kept] == [scores[1]]
    assert _post(client, scene, params={"score_threshold": 1.0}).json()["objects"] == []


def test_format_kitti_lines_match_json(client, scene) -> None:
    doc = _post(client, scene).json()
    resp = _post(client, scene, params={"format": "kitti"})
    assert resp.status_code == 200
    assert resp.headers["content-type"].startswith("text/plain")
    labels = parse_labels(resp.text)
    assert len(labels) == len(doc["objects"]) == 2
    assert all(len(line.split()) == 16 for line in resp.text.splitlines())
    for lab, obj in zip(labels, doc["objects"]):
        np.testing.assert_allclose(lab.location, obj["location"], atol=1e-3)
        np.testing.assert_allclose(lab.bbox, obj["box_left"], atol=0.01)
        assert lab.score == pytest.approx(obj["score"], abs=1e-4)
    assert "network" in resp.headers["server-timing"]


def test_no_objects_gives_empty_list_and_empty_kitti(client, scene) -> None:
    black = encode_png(np.zeros_like(scene["left"]))
    body = _post(client, scene, left=black, right=black).json()
    assert body["objects"] == []
    resp = _post(client, scene, left=black, right=black, params={"format": "kitti"})
    assert resp.status_code == 200 and resp.text == ""


def test_plain_intrinsics_instead_of_calib(client, scene) -> None:
    """fx, fy, cx, cy, baseline give the left camera's frame (P2 = K [I|0])."""
    st = scene["stereo"]
    data = {"fx": st.fx, "fy": st.fy, "cx": st.cx, "cy": st.cy, "baseline": st.baseline_m}
    files = detect_files(scene["left_png"], scene["right_png"])
    resp = client.post("/detect", files=files, data=data, params={"align": "false"})
    assert resp.status_code == 200, resp.text
    with_calib = _post(client, scene, params={"align": "false"}).json()["objects"]
    plain = resp.json()["objects"]
    assert len(plain) == len(with_calib) == 2
    # same camera up to P2's own translation (~6 cm in x): the rect frame of the KITTI calib
    offset = st.left_translation
    for a, b in zip(plain, with_calib):
        np.testing.assert_allclose(np.array(a["location"]), np.array(b["location"]) + offset, atol=0.05)


def test_calib_as_text_field(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"])
    resp = client.post("/detect", files=files, data={"calib": scene["calib"]})
    assert resp.status_code == 200, resp.text
    assert resp.json()["objects"] == _post(client, scene).json()["objects"]


@pytest.mark.parametrize("variant", ["jpeg", "gray", "rgba", "png16", "bgr_channels"])
def test_image_variants_decode(client, scene, variant) -> None:
    left, right = scene["left"], scene["right"]
    if variant == "jpeg":
        lb, rb = encode_jpeg(left), encode_jpeg(right)
        expect = 2
    elif variant == "gray":  # gray has no pure colour: a decodable image with no toy objects
        lb = cv2.imencode(".png", cv2.cvtColor(left, cv2.COLOR_RGB2GRAY))[1].tobytes()
        rb = cv2.imencode(".png", cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))[1].tobytes()
        expect = 0
    elif variant == "rgba":
        alpha = np.full(left.shape[:2] + (1,), 255, np.uint8)
        lb = cv2.imencode(".png", np.concatenate([left[:, :, ::-1], alpha], 2))[1].tobytes()
        rb = cv2.imencode(".png", np.concatenate([right[:, :, ::-1], alpha], 2))[1].tobytes()
        expect = 2
    elif variant == "png16":
        lb = cv2.imencode(".png", left[:, :, ::-1].astype(np.uint16) * 257)[1].tobytes()
        rb = cv2.imencode(".png", right[:, :, ::-1].astype(np.uint16) * 257)[1].tobytes()
        expect = 2
    else:  # channels swapped: red object becomes blue, green stays green; still two objects
        lb, rb = encode_png(left[:, :, ::-1]), encode_png(right[:, :, ::-1])
        expect = 2
    resp = _post(client, scene, left=lb, right=rb, left_type="application/octet-stream")
    assert resp.status_code == 200, resp.text
    assert len(resp.json()["objects"]) == expect
    if variant in ("rgba", "png16"):  # lossless: exactly the 8-bit RGB result
        assert resp.json()["objects"] == _post(client, scene).json()["objects"]


def test_short_side_policy_maps_back(contract_model_short_side, scene) -> None:
    """A policy with different x/y rounding (short side 150 px of 224) still maps boxes back."""
    with app_client(contract_model_short_side) as c:
        body = _post(c, scene).json()
        assert body["model"]["name"] == "contract-ss"
    tol = 224 / 150 * 2 + 0.5
    objects = sorted(body["objects"], key=lambda o: o["box_left"][0])
    drawn = sorted(scene["drawn"], key=lambda d: d["box_left"][0])
    assert len(objects) == 2
    for obj, ref in zip(objects, drawn):
        np.testing.assert_allclose(obj["box_left"], ref["box_left"], atol=tol)
        np.testing.assert_allclose(obj["box_right"], ref["box_right"], atol=tol)
