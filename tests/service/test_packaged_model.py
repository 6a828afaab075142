"""The packaged default model and demo pair (service/models, service/demo): a real exported network.

These are committed artifacts the service promises to serve from any directory, so they are
required here, not skipped when missing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tests.support.service import detect_files, wait_ready
from fastapi.testclient import TestClient

from geometry.calib import read_calib
from geometry.kitti.labels import parse_labels, read_labels
from service.app import create_app
from service.inference.detector import Detector
from service.schemas import DetectResponse
from service.settings import ServiceSettings, default_model_path, demo_dir


@pytest.fixture(scope="module")
def packaged_client():
    # the default path itself (ServiceSettings() resolves to it: test_service_health)
    with TestClient(create_app(ServiceSettings(model=default_model_path()))) as c:
        wait_ready(c, timeout_s=120)
        yield c


@pytest.fixture(scope="module")
def demo_files() -> dict[str, bytes]:
    d = demo_dir()
    return {"left": (d / "left.png").read_bytes(), "right": (d / "right.png").read_bytes(),
            "calib": (d / "calib.txt").read_text()}


def test_packaged_artifacts_exist() -> None:
    model = default_model_path()
    assert model.is_file(), f"{model} missing"
    assert model.stat().st_size <= 25 * 1024 * 1024  # docs/CONTRACTS.md, "Artifacts"
    assert (model.parent / "MODEL_CARD.md").is_file()
    for name in ("left.png", "right.png", "calib.txt"):
        assert (demo_dir() / name).is_file()
    read_calib(demo_dir() / "calib.txt")  # a valid rectified calibration


def test_packaged_model_metadata(packaged_client) -> None:
    doc = packaged_client.get("/v1/model").json()
    assert doc["preset"] == "lite"
    assert doc["classes"] and doc["input_policy"]["pad_multiple"] >= 1
    assert set(doc["dimension_priors"]) == set(doc["classes"])


def test_packaged_model_on_the_demo_pair(packaged_client, demo_files) -> None:
    files = detect_files(demo_files["left"], demo_files["right"], demo_files["calib"])
    resp = packaged_client.post("/detect", files=files)
    assert resp.status_code == 200, resp.text
    body = DetectResponse.model_validate(resp.json())
    assert body.model.preset == "lite"
    assert len(body.objects) >= 1
    w, h = body.image.width, body.image.height
    for obj in body.objects:  # in front of the camera, boxes inside the submitted image
        assert obj.location[2] > 0
        for box in (obj.box_left, obj.box_right):
            assert 0 <= box[0] <= box[2] <= w - 1 and 0 <= box[1] <= box[3] <= h - 1, box
    kitti = packaged_client.post("/detect", files=files, params={"format": "kitti"})
    assert len(parse_labels(kitti.text)) == len(body.objects)
    again = packaged_client.post("/detect", files=files).json()
    assert again["objects"] == resp.json()["objects"]  # deterministic


def test_detect_cli_defaults_to_the_packaged_model(tmp_path) -> None:
    """From another directory, with no --model: the installed package's model and demo pair."""
    d = demo_dir()
    out = tmp_path / "out.json"
    env = {k: v for k, v in os.environ.items() if k != "STEREO_RCNN_MODEL"}
    cmd = [sys.executable, "-m", "stereo_rcnn", "detect", "--left", str(d / "left.png"), "--right",
           str(d / "right.png"), "--calib", str(d / "calib.txt"), "--threads", "1", "-o", str(out)]
    res = subprocess.run(cmd, cwd=tmp_path, env={**env, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["model"]["preset"] == "lite" and doc["image"]["width"] > 0
    assert Path(Detector(default_model_path(), intra_op_threads=1).info.path) == default_model_path()


def _iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) x1 y1 x2 y2 -> (N, M) IoU."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def test_packaged_model_finds_the_demo_cars_where_they_are(packaged_client, demo_files) -> None:
    """A real network through the whole service: the clearly visible cars of the demo's ground truth
    are found (in ``objects`` or ``uncertain``) at their 2D boxes (submitted pixels, not the network
    input) and depths (rect), and what ``objects`` holds is right."""
    labels = [o for o in read_labels(demo_dir() / "label.txt")
              if o.type == "Car" and o.occluded == 0 and o.truncated <= 0.15 and o.bbox[3] - o.bbox[1] >= 25]
    assert len(labels) >= 3
    files = detect_files(demo_files["left"], demo_files["right"], demo_files["calib"])
    answer = packaged_client.post("/detect", files=files).json()
    found = [o for o in answer["objects"] + answer["uncertain"] if o["score"] >= 0.5]
    assert answer["objects"] and found
    iou = _iou_2d(np.array([o.bbox for o in labels]), np.array([o["box_left"] for o in found]))
    for i, lab in enumerate(labels):
        j = int(np.argmax(iou[i]))
        assert iou[i, j] >= 0.5, (lab, found[j]["box_left"])
        z_gt, z = lab.location[2], found[j]["location"][2]
        assert abs(z - z_gt) <= 0.1 * z_gt + 0.5, (z, z_gt)
    # what the answer calls likely right is: every object is a labelled vehicle within 5 % of its depth
    vehicles = [o for o in read_labels(demo_dir() / "label.txt") if o.type in ("Car", "Van")]
    iou = _iou_2d(np.array([o["box_left"] for o in answer["objects"]]), np.array([v.bbox for v in vehicles]))
    for obj, row in zip(answer["objects"], iou):
        match = vehicles[int(np.argmax(row))]
        assert row.max() >= 0.5 and abs(obj["location"][2] - match.location[2]) <= 0.05 * match.location[2], obj


def test_test_time_flip_measures_the_demo_cars_again_and_keeps_them() -> None:
    """``test_time_flip``: the network also runs on the mirrored, swapped pair; the same cars come
    out, their projected boxes moved by the second look (a few pixels) and their depths still right."""
    from service.app import load_detector
    from service.request.images import decode_pair, read_header

    d = demo_dir()
    lb, rb = (d / "left.png").read_bytes(), (d / "right.png").read_bytes()
    left, right = decode_pair(lb, read_header(lb, "left"), rb, read_header(rb, "right"))
    stereo = read_calib(d / "calib.txt").stereo
    plain = Detector(default_model_path(), intra_op_threads=1).detect(left, right, stereo)
    flipping = load_detector(ServiceSettings(model=default_model_path(), threads=1, test_time_flip=True))
    assert flipping.test_time_flip
    both = flipping.detect(left, right, stereo)
    np.testing.assert_array_equal(both.detections.scores, plain.detections.scores)
    # the packaged model has both box regressors: its 2D boxes stay, its projected boxes move
    np.testing.assert_array_equal(both.detections.boxes_left, plain.detections.boxes_left)
    shift = np.abs(both.detections.projected_boxes_left - plain.detections.projected_boxes_left).max(axis=1)
    confident = plain.detections.scores >= 0.5
    assert confident.sum() >= 3
    assert np.all(shift[confident] < 8.0) and np.any(shift[confident] > 0.05), shift
    labels = [o for o in read_labels(d / "label.txt")
              if o.type == "Car" and o.occluded == 0 and o.truncated <= 0.15 and o.bbox[3] - o.bbox[1] >= 25]
    boxes = both.detections.boxes_left[confident]
    iou = _iou_2d(np.array([o.bbox for o in labels]), boxes)
    for i, lab in enumerate(labels):
        j = int(np.argmax(iou[i]))
        assert iou[i, j] >= 0.5, (lab, boxes[j])
        z_gt, z = lab.location[2], both.objects.location[np.flatnonzero(confident)[j], 2]
        assert abs(z - z_gt) <= 0.1 * z_gt + 0.5, (z, z_gt)
