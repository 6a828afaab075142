"""POST /detect with a raw pair and its OpenCV stereo calibration: rectified by the server, answered in
the raw left camera's frame, the same boxes as the rectified pair gives (issue: your own camera)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry.calib import RectifiedStereo
from geometry.kitti.dataset import KittiFolder
from geometry.synth.render import render_frame
from geometry.synth.rig import StereoRig
from geometry.synth.settings import SynthSettings
from tests.support import REPO
from geometry.synth.raw_pairs import RawRig, make_raw_pair
from tests.support.service import app_client, calib_text, detect_files, encode_png

MODEL = REPO / "service" / "models" / "default.onnx"
# all boxes, confident or not: the comparison is of the geometry, not of the thresholds
ALL = {"min_score_3d": 0.0}


@pytest.fixture(scope="module")
def client():
    with app_client(MODEL, rectification_cache=2) as c:
        yield c


def _post(client, left, right, calib: str, **params):
    files = detect_files(encode_png(left), encode_png(right))
    files["calib"] = ("calib.yml", calib.encode(), "application/octet-stream")
    return client.post("/detect", files=files, params={**ALL, **params})


def _box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _pairs(rectified: dict, raw: dict, min_score: float) -> list[tuple[dict, dict]]:
    """Objects of the two answers that are the same detection: their left boxes overlap with IoU >= 0.5
    (both rectified images are nearly the same camera), greedily by score."""
    free = list(raw["objects"])
    out = []
    for obj in sorted(rectified["objects"], key=lambda o: -o["score"]):
        if obj["score"] < min_score or not free:
            continue
        best = max(free, key=lambda o: _box_iou(obj["box_left"], o["box_left"]))
        if _box_iou(obj["box_left"], best["box_left"]) >= 0.5:
            out.append((obj, best))
            free.remove(best)
    return out


def _assert_same_place(obj: dict, raw_obj: dict, Ql: np.ndarray, fb: float) -> None:
    """The raw answer's box is the rectified one's taken into the raw frame (``x_raw = Ql x_rect``), to
    within 0.5 px of disparity and 0.5 degree of bearing: resampling the images twice (to make them
    raw, then to rectify them) and cv2.stereoRectify's slightly other rectified camera move the
    matched texture by a fraction of a pixel, which at depth z is ``z**2 / (f b)`` metres per pixel."""
    expected = Ql @ np.asarray(obj["location"])
    got = np.asarray(raw_obj["location"])
    assert abs(fb / got[2] - fb / expected[2]) <= 0.5, (got, expected)
    bearing = np.degrees(np.arctan2(got[0], got[2]) - np.arctan2(expected[0], expected[2]))
    assert abs(bearing) <= 0.5, (got, expected)


def _inside(obj: dict, doc: dict, margin_px: float = 40.0) -> bool:
    """Well inside the image: the raw view and its rectification crop the border differently, and a
    box cut by the border is solved from fewer edges (another, not a wrong, answer)."""
    x1, y1, x2, y2 = obj["box_left"]
    w, h = doc["image"]["width"], doc["image"]["height"]
    return x1 >= margin_px and y1 >= margin_px and x2 <= w - margin_px and y2 <= h - margin_px


def test_a_synthetic_rig_round_trips(client) -> None:
    """A pair rendered with another rig (800 px, 0.3 m, 960x540), made raw with a known distortion and
    about a degree between the cameras: its answers are the rectified pair's, in the raw frame.
    The tolerance (3 % in depth) covers resampling twice and cv2.stereoRectify's slightly other
    rectified camera (its focal length and principal point move by a fraction of a pixel)."""
    settings = SynthSettings(rig=StereoRig(960, 540, 800.0, 0.3))
    frame = render_frame(np.random.default_rng([7, 3]), settings)
    rectified = client.post("/detect", files=detect_files(encode_png(frame.left), encode_png(frame.right),
                                                          calib_text(frame.stereo)), params=ALL).json()
    raw_left, raw_right, yml = make_raw_pair(frame.left, frame.right, frame.stereo)
    raw = _post(client, raw_left, raw_right, yml).json()
    assert rectified["frame"] == "rect" and raw["frame"] == "raw_left"
    assert raw["rectified"]["width"] == 960 and raw["rectified"]["height"] == 540
    Ql, fb = RawRig.default().Ql, 800.0 * 0.3
    pairs = _pairs(rectified, raw, min_score=0.5)
    confident = [o for o in rectified["objects"] if o["score"] >= 0.5 and _inside(o, rectified)]
    assert confident and all(any(p[0] is o for p in pairs) for o in confident)  # each one found again
    for obj, raw_obj in pairs:
        if _inside(obj, rectified):
            _assert_same_place(obj, raw_obj, Ql, fb)
    # corners_left are in the submitted raw image: inside it for a box well inside the view
    for obj in raw["objects"]:
        if obj["corners_left"] is not None:
            uv = np.asarray(obj["corners_left"])
            assert uv.shape == (8, 2) and np.isfinite(uv).all()


def test_the_kitti_frame_made_raw_agrees(client, kitti_demo) -> None:
    """The real KITTI frame, made raw: the model finds the same things in the raw and the rectified
    pair, and the 3D boxes it trusts (``score_3d`` >= 0.3 in both) are in the same place. Its boxes
    on a real photo that it rates near 0 are not stable under resampling (the network's outputs move
    a little and the alignment settles in another minimum), so only their 2D boxes are compared."""
    folder = KittiFolder(kitti_demo.parent, subset=kitti_demo.name)
    left, right = folder.read_left("srcnn_demo"), folder.read_right("srcnn_demo")
    kitti = folder.calib("srcnn_demo").stereo
    # the rig of the raw views: KITTI's intrinsics, the left camera at the rect origin
    stereo = RectifiedStereo.from_intrinsics(kitti.fx, kitti.fy, kitti.cx, kitti.cy, kitti.baseline_m)
    rectified = client.post("/detect", files=detect_files(encode_png(left), encode_png(right), calib_text(stereo)),
                            params=ALL).json()
    raw_left, raw_right, yml = make_raw_pair(left, right, stereo)
    raw = _post(client, raw_left, raw_right, yml).json()
    pairs = _pairs(rectified, raw, min_score=0.1)
    confident = [o for o in rectified["objects"] if o["score"] >= 0.1]
    assert pairs and len(pairs) >= len(confident) - 1, (len(pairs), len(confident))
    for obj, raw_obj in pairs:
        if obj["score_3d"] >= 0.3 and raw_obj["score_3d"] >= 0.3 and _inside(obj, rectified):
            _assert_same_place(obj, raw_obj, RawRig.default().Ql, stereo.fx * stereo.baseline_m)


def test_kitti_lines_and_picture_of_a_raw_pair(client) -> None:
    frame = render_frame(np.random.default_rng([7, 3]), SynthSettings(rig=StereoRig(960, 540, 800.0, 0.3)))
    raw_left, raw_right, yml = make_raw_pair(frame.left, frame.right, frame.stereo)
    doc = _post(client, raw_left, raw_right, yml).json()
    text = _post(client, raw_left, raw_right, yml, format="kitti").text
    lines = [line.split() for line in text.splitlines()]
    assert len(lines) == len(doc["objects"])
    for fields, obj in zip(lines, doc["objects"]):  # the same raw-frame location
        np.testing.assert_allclose([float(v) for v in fields[11:14]], obj["location"], atol=2e-2)
    png = _post(client, raw_left, raw_right, yml, format="png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("change, message", [
    ({"T": [-0.001, 0.0, 0.0]}, "baseline"),
    ({"R": [[0.94, 0.0, 0.342], [0.0, 1.0, 0.0], [-0.342, 0.0, 0.94]]}, "rotated"),
    ({"K1": [[0.0, 0, 480], [0, 800.0, 270], [0, 0, 1]]}, "focal length"),
    ({"D1": [[0.1, 0.2]]}, "D1"),
    ({"distortion_model": "fisheye"}, "fisheye"),
    ({"image_width": 1920, "image_height": 1080}, "made for 1920x1080"),
    ({"D1": [-0.3, 0.0, 0.05, 0.05, 0.0], "D2": [-0.3, 0.0, 0.05, 0.05, 0.0]}, "valid"),
])
def test_bad_calibrations_are_422_and_not_cached(client, change, message) -> None:
    frame = render_frame(np.random.default_rng([7, 4]), SynthSettings(rig=StereoRig(960, 540, 800.0, 0.3)))
    raw_left, raw_right, _ = make_raw_pair(frame.left, frame.right, frame.stereo)
    rig = RawRig.default()
    calib = {"K1": frame.stereo.P2[:, :3].tolist(), "D1": rig.D1.tolist(), "K2": frame.stereo.P2[:, :3].tolist(),
             "D2": rig.D2.tolist(), "R": (rig.Qr @ rig.Ql.T).tolist(),
             "T": (-0.3 * rig.Qr @ np.array([1.0, 0.0, 0.0])).tolist(), **change}
    cached = len(client.app.state.rectifier)
    resp = _post(client, raw_left, raw_right, json.dumps(calib))
    assert resp.status_code == 422, resp.text
    err = resp.json()["error"]
    assert err["field"] == "calib" and message in err["message"]
    assert len(client.app.state.rectifier) == cached
