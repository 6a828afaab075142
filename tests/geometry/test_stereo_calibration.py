"""geometry.stereo_calibration and geometry.rectification: OpenCV stereo calibrations read, checked, rectified."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from geometry.calib import RectifiedStereo
from geometry.errors import CalibrationError
from geometry.rectification import rectify
from geometry.stereo_calibration import looks_like_opencv, parse_stereo_calibration
from geometry.synth.raw_pairs import RawRig

K = np.array([[800.0, 0.0, 639.5], [0.0, 800.0, 359.5], [0.0, 0.0, 1.0]])
RIG = RawRig.default()
R = RIG.Qr @ RIG.Ql.T
T = -0.2 * RIG.Qr @ np.array([1.0, 0.0, 0.0])


def _yaml(names=("K1", "D1", "K2", "D2", "R", "T"), size=(1280, 720), **override) -> str:
    values = {"K1": K, "D1": RIG.D1.reshape(1, -1), "K2": K, "D2": RIG.D2.reshape(1, -1), "R": R, "T": T.reshape(3, 1)}
    values.update(override)
    fs = cv2.FileStorage(".yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    for name, key in zip(names, ("K1", "D1", "K2", "D2", "R", "T")):
        fs.write(name, np.asarray(values[key], np.float64))
    if size is not None:
        fs.write("image_width", size[0])
        fs.write("image_height", size[1])
    return fs.releaseAndGetString()


def _json(**override) -> str:
    values = {"K1": K.tolist(), "D1": RIG.D1.tolist(), "K2": K.tolist(), "D2": RIG.D2.tolist(), "R": R.tolist(),
              "T": T.tolist()}
    values.update(override)
    return json.dumps(values)


@pytest.mark.parametrize("text", [_yaml(), _yaml(names=("M1", "D1", "M2", "D2", "R", "T")), _json(),
                                  # OpenCV 4's header and OpenCV's own JSON (opencv-matrix objects)
                                  _yaml().replace("%YAML 1.2", "%YAML:1.0", 1)])
def test_every_format_reads_the_same_rig(text) -> None:
    assert looks_like_opencv(text)
    cal = parse_stereo_calibration(text)
    np.testing.assert_allclose(cal.K1, K)
    np.testing.assert_allclose(cal.R, R, atol=1e-12)
    np.testing.assert_allclose(cal.T, T, atol=1e-12)
    assert cal.baseline_m == pytest.approx(0.2)
    assert 0.5 < cal.rotation_deg < 3.0


def test_opencv_json_matrices() -> None:
    fs = cv2.FileStorage(".json", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    for name, value in (("K1", K), ("D1", RIG.D1), ("K2", K), ("D2", RIG.D2), ("R", R), ("T", T)):
        fs.write(name, np.asarray(value, np.float64).reshape(value.shape if value.ndim == 2 else (-1, 1)))
    cal = parse_stereo_calibration(fs.releaseAndGetString())
    assert cal.baseline_m == pytest.approx(0.2)


def test_kitti_text_is_not_opencv() -> None:
    assert not looks_like_opencv("P0: 7.2e2 0 6.0e2 0 0 7.2e2 1.7e2 0 0 0 1 0\n")


@pytest.mark.parametrize("text, message", [
    (_yaml(names=("K1", "D1", "K2", "D2", "R", "X")), "no T"),
    (_json(K1=[[800.0, 0, 639.5], [0, 800.0, 359.5]]), "K1 must be a 3x3"),
    (_json(K1=[[float("nan"), 0, 639.5], [0, 800.0, 359.5], [0, 0, 1]]), "K1 holds a value that is not a finite"),
    (_json(K2=[[-800.0, 0, 639.5], [0, 800.0, 359.5], [0, 0, 1]]), "K2 has a focal length that is not positive"),
    (_json(D1=[0.1, 0.2, 0.3]), "D1 must have"),
    (_json(T=[-0.005, 0, 0]), "baseline"),
    (_json(T=[-6.0, 0, 0]), "baseline"),
    (_json(T=[0.2, 0, 0]), "to the left"),
    (_json(T=[0.0, -0.2, 0]), "side-by-side"),
    (_json(R=(cv2.Rodrigues(np.radians([0.0, 20.0, 0.0]).reshape(3, 1))[0]).tolist()), "rotated 20.0 degrees"),
    (_json(R=(2 * np.eye(3)).tolist()), "not a rotation"),
    (_json(R=[1e308, 0.0, 0.0]), "Rodrigues vector does not give a rotation"),
    (_json(K1=[[800.0, 1e6, 639.5], [0, 800.0, 359.5], [0, 0, 1]]), "K1 has a skew"),
    (_json(distortion_model="fisheye"), "fisheye"),
    ("%YAML:1.0\nK1: [1, 2\n", "not a KITTI calib file nor a readable OpenCV"),
    ("%YAML:1.0\nK1: !!opencv-matrix\n   rows: 30000\n   cols: 30000\n   dt: d\n   data: [ 1. ]\n", "at most 16"),
    ("{\"K1\": " + "[" * 5000 + "]" * 5000 + "}", "OpenCV"),
    ("%YAML:1.0\nK1: 1\x00\n", "NUL"),
])
def test_bad_calibrations_name_what_is_wrong(text, message) -> None:
    with pytest.raises(CalibrationError, match=message):
        parse_stereo_calibration(text)


def test_rectification_of_a_known_rig() -> None:
    rect = rectify(parse_stereo_calibration(_yaml()), 1280, 720)
    assert isinstance(rect.stereo, RectifiedStereo)
    assert rect.stereo.baseline_m == pytest.approx(0.2, rel=1e-6)
    assert rect.valid_fraction > 0.8
    # the rectified frame is the rig's up to the tilt cv2.stereoRectify shares between the cameras
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(rect.R1 @ RIG.Ql)[0]))
    assert angle < 0.5
    # a point of the rectified frame -> the raw frame -> the raw image, against projectPoints directly
    p_rect = np.array([[2.0, 1.0, 20.0]])
    p_raw = rect.to_raw_points(p_rect)
    np.testing.assert_allclose(p_raw, p_rect @ rect.R1)
    uv = rect.project_raw(p_raw)
    ref, _ = cv2.projectPoints(p_raw.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K, RIG.D1)
    np.testing.assert_allclose(uv.reshape(2), ref.reshape(2), atol=1e-9)
    assert np.isnan(rect.project_raw(np.array([[0.0, 0.0, -1.0]]))).all()


def test_rectification_refuses_another_size_and_a_mostly_invalid_view() -> None:
    cal = parse_stereo_calibration(_yaml())
    with pytest.raises(CalibrationError, match="made for 1280x720"):
        rectify(cal, 640, 360)
    strong = parse_stereo_calibration(_json(D1=[-0.3, 0.0, 0.05, 0.05, 0.0], D2=[-0.3, 0.0, 0.05, 0.05, 0.0]))
    with pytest.raises(CalibrationError, match="valid"):
        rectify(strong, 1280, 720)
