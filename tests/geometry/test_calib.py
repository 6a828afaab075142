"""KITTI calibration files and the rectified stereo camera, on the real KITTI frame and by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geometry.calib import KITTI_P2, KITTI_P3, KittiCalib, RectifiedStereo, parse_calib, read_calib
from geometry.errors import CalibrationError, GeometryError, KittiFormatError

K = np.array([[700.0, 0.0, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]])


def _demo_path(kitti_demo: Path) -> Path:
    return kitti_demo / "calib" / "srcnn_demo.txt"


def _line(key: str, mat: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(mat).ravel())


def _text(**mats: np.ndarray) -> str:
    return "\n".join(_line(k, v) for k, v in mats.items()) + "\n"


# --- the real KITTI calib ------------------------------------------------------------------------
def test_real_kitti_calib(kitti_demo: Path) -> None:
    calib = read_calib(_demo_path(kitti_demo))
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        assert getattr(calib, key) is not None, key
    assert calib.R0_rect.shape == (3, 3) and calib.Tr_velo_to_cam.shape == (3, 4)
    st = calib.stereo
    assert st.baseline_m == pytest.approx(0.5327, abs=1e-4)
    assert st.fx == pytest.approx(721.5377) and st.fy == pytest.approx(721.5377)
    assert st.cx == pytest.approx(609.5593) and st.cy == pytest.approx(172.854)
    # P2's own translation is kept, as in the file
    np.testing.assert_allclose(st.P2[:, 3], [44.85728, 0.2163791, 0.002745884], rtol=1e-9)
    np.testing.assert_allclose(st.P2, KITTI_P2, rtol=1e-12)
    np.testing.assert_allclose(st.P3, KITTI_P3, rtol=1e-12)
    # and the left camera sits ~6 cm from rect's origin: K [I | t] with t = K^-1 p4
    t = st.left_translation
    np.testing.assert_allclose(st.P2, K_of(st) @ np.hstack([np.eye(3), t[:, None]]), atol=1e-9)
    assert t[0] == pytest.approx(0.0599, abs=2e-4)


def K_of(st: RectifiedStereo) -> np.ndarray:
    return np.array([[st.fx, 0.0, st.cx], [0.0, st.fy, st.cy], [0.0, 0.0, 1.0]])


def test_projection_uses_the_full_P2(kitti_demo: Path) -> None:
    st = read_calib(_demo_path(kitti_demo)).stereo
    xyz = np.array([[2.0, 1.5, 10.0], [-5.0, 1.6, 30.0]])
    with_p2 = st.project_left(xyz)
    plain = xyz @ K_of(st).T
    plain = plain[:, :2] / plain[:, 2:]
    # KITTI's P2 translation moves a point at 10 m by ~4 px: dropping it is a real error
    assert np.abs(with_p2 - plain).max() > 1.0
    manual = np.hstack([xyz, np.ones((2, 1))]) @ st.P2.T
    np.testing.assert_allclose(with_p2, manual[:, :2] / manual[:, 2:], rtol=1e-12)
    # same row in both views up to KITTI's tiny y offset; disparity = fx * b / depth
    right = st.project_right(xyz)
    np.testing.assert_allclose(right[:, 1], with_p2[:, 1], atol=0.25)
    disparity = with_p2[:, 0] - right[:, 0]
    np.testing.assert_allclose(disparity, st.fx * st.baseline_m / xyz[:, 2], rtol=2e-3)


def test_lidar_points_land_in_the_image(kitti_demo: Path) -> None:
    calib = read_calib(_demo_path(kitti_demo))
    velo = np.fromfile(kitti_demo / "velodyne" / "srcnn_demo.bin", dtype=np.float32).reshape(-1, 4)
    xyz1 = np.hstack([velo[:, :3].astype(np.float64), np.ones((len(velo), 1))])
    rect = (xyz1 @ calib.rect_from_velo().T)[:, :3]
    front = rect[rect[:, 2] > 2.0]
    uv = calib.stereo.project_left(front)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (uv[:, 1] >= 0) & (uv[:, 1] < 375)
    assert inside.mean() > 0.3
    # the road under the car is ~1.65 m below the cameras (y down)
    near_road = front[(front[:, 2] < 15) & (np.abs(front[:, 0]) < 3)]
    assert np.percentile(near_road[:, 1], 90) == pytest.approx(1.65, abs=0.2)


def test_text_round_trip(kitti_demo: Path) -> None:
    calib = read_calib(_demo_path(kitti_demo))
    again = parse_calib(calib.to_text(), "again")
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_allclose(getattr(again, key), getattr(calib, key), rtol=1e-12, atol=0)


def test_rect_from_velo_composes_R0_and_Tr() -> None:
    r0 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tr = np.hstack([np.eye(3), [[1.0], [2.0], [3.0]]])
    calib = parse_calib(_text(P2=np.hstack([K, np.zeros((3, 1))]), P3=np.hstack([K, [[-350.0], [0], [0]]]),
                              R0_rect=r0, Tr_velo_to_cam=tr))
    point = np.array([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(calib.rect_from_velo() @ point, [-2.0, 2.0, 3.0, 1.0])
    no_velo = KittiCalib(P2=calib.P2, P3=calib.P3)
    with pytest.raises(CalibrationError):
        no_velo.rect_from_velo()


def test_tracking_style_names_are_understood() -> None:
    text = _text(P2=np.hstack([K, np.zeros((3, 1))]), P3=np.hstack([K, [[-350.0], [0], [0]]]),
                 R_rect=np.eye(3), Tr_velo_cam=np.hstack([np.eye(3), np.ones((3, 1))]))
    calib = parse_calib(text)
    np.testing.assert_array_equal(calib.R0_rect, np.eye(3))
    assert calib.Tr_velo_to_cam is not None and calib.Tr_velo_to_cam[0, 3] == 1.0


def test_unknown_keys_are_kept_aside() -> None:
    text = _text(P2=np.hstack([K, np.zeros((3, 1))]), P3=np.hstack([K, [[-350.0], [0], [0]]])) + "S_02: 1242 375\n"
    calib = parse_calib(text)
    np.testing.assert_array_equal(calib.extra["S_02"], [1242.0, 375.0])


# --- the rectified pair check -------------------------------------------------------------------
def _pair() -> tuple[np.ndarray, np.ndarray]:
    return np.hstack([K, np.zeros((3, 1))]), np.hstack([K, [[-0.54 * 700.0], [0.0], [0.0]]])


@pytest.mark.parametrize("change, word", [
    (lambda P3: P3.__setitem__((0, 0), 701.0), "fx"),
    (lambda P3: P3.__setitem__((1, 1), 712.0), "fy"),
    (lambda P3: P3.__setitem__((1, 2), 181.0), "cy"),
    (lambda P3: P3.__setitem__((0, 1), 3.0), "skew"),
    (lambda P3: P3.__setitem__((2, 0), 0.01), "last row"),
    (lambda P3: P3.__setitem__((0, 3), 350.0), "baseline"),
])
def test_non_rectified_pair_raises(change, word: str) -> None:
    P2, P3 = _pair()
    RectifiedStereo(P2, P3)  # the unchanged pair is fine
    change(P3)
    with pytest.raises(CalibrationError, match=word):
        RectifiedStereo(P2, P3)


def test_non_rectified_calib_file_raises_naming_the_file(tmp_path: Path) -> None:
    P2, P3 = _pair()
    P3[1, 1] = 650.0
    path = tmp_path / "000001.txt"
    path.write_text(_text(P2=P2, P3=P3))
    with pytest.raises(KittiFormatError, match="not a rectified pair") as info:
        read_calib(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, GeometryError) and isinstance(info.value, ValueError)


def test_bad_matrices_raise() -> None:
    P2, P3 = _pair()
    with pytest.raises(GeometryError):
        RectifiedStereo(P2[:2], P3)
    P2[0, 0] = np.nan
    with pytest.raises(CalibrationError):
        RectifiedStereo(P2, P3)
    P2, P3 = _pair()
    P2[0, 0] = P3[0, 0] = -700.0
    with pytest.raises(CalibrationError, match="positive"):
        RectifiedStereo(P2, P3)


def test_stereo_keeps_its_own_copy() -> None:
    P2, P3 = _pair()
    st = RectifiedStereo(P2, P3)
    P2[0, 3] = 99.0  # the caller's arrays stay writable and changing them changes nothing
    assert st.P2[0, 3] == 0.0
    with pytest.raises(ValueError):
        st.P2[0, 0] = 1.0


# --- plain intrinsics -------------------------------------------------------------------------------
def test_from_intrinsics() -> None:
    st = RectifiedStereo.from_intrinsics(fx=700.0, fy=710.0, cx=600.0, cy=180.0, baseline_m=0.54)
    assert (st.fx, st.fy, st.cx, st.cy) == (700.0, 710.0, 600.0, 180.0)
    assert st.baseline_m == pytest.approx(0.54)
    np.testing.assert_array_equal(st.P2, np.hstack([K, np.zeros((3, 1))]))
    np.testing.assert_array_equal(st.left_translation, np.zeros(3))
    xyz = np.array([[1.0, 0.5, 20.0]])
    left, right = st.project_left(xyz), st.project_right(xyz)
    np.testing.assert_allclose(left, [[635.0, 197.75]])
    np.testing.assert_allclose(left[:, 0] - right[:, 0], 700.0 * 0.54 / 20.0)
    np.testing.assert_allclose(left[:, 1], right[:, 1])
    # its KITTI calib text reads back as the same camera
    again = parse_calib(st.to_kitti_calib().to_text()).stereo
    np.testing.assert_allclose(again.P3, st.P3)


@pytest.mark.parametrize("kwargs", [
    dict(fx=0.0), dict(fy=-1.0), dict(baseline_m=0.0), dict(baseline_m=-0.5), dict(cx=-1.0),
    dict(fx=float("nan")), dict(baseline_m=float("inf")),
])
def test_from_intrinsics_rejects_bad_values(kwargs: dict) -> None:
    args = dict(fx=700.0, fy=700.0, cx=600.0, cy=180.0, baseline_m=0.54) | kwargs
    with pytest.raises(CalibrationError):
        RectifiedStereo.from_intrinsics(**args)


# --- malformed files: one error type naming the file, the line and the reason ---------------------
GOOD = _text(P2=_pair()[0], P3=_pair()[1])


@pytest.mark.parametrize("bad_line, reason", [
    ("R0_rect: 1 0 0 0 1 0 0 0", "R0_rect needs 9 values, got 8"),
    ("Tr_velo_to_cam: 1 0 0 x 0 1 0 0 0 0 1 0", "non-numeric"),
    ("P0 1 2 3", "expected 'KEY: values'"),
    ("R0_rect: 1 0 0 0 nan 0 0 0 1", "non-finite"),
    (": 1 2 3", "empty key"),
    (_line("P2", _pair()[0]), "P2 appears twice"),
])
def test_malformed_line_names_file_and_line(tmp_path: Path, bad_line: str, reason: str) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(GOOD + "\n" + bad_line + "\n")  # the bad line is line 4 (line 3 is blank)
    with pytest.raises(KittiFormatError) as info:
        read_calib(path)
    err = info.value
    assert err.source == str(path) and err.line == 4 and reason in err.reason
    assert str(err).startswith(f"{path}:4: ")


def test_missing_required_matrix_and_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(KittiFormatError, match="missing P3") as info:
        parse_calib(_line("P2", _pair()[0]) + "\n", source="only_p2.txt")
    assert str(info.value).startswith("only_p2.txt: ")
    with pytest.raises(KittiFormatError, match="cannot read"):
        read_calib(tmp_path / "nope.txt")
    binary = tmp_path / "bin.txt"
    binary.write_bytes(b"\xff\xfe\x00P2")
    with pytest.raises(KittiFormatError, match=str(binary)):
        read_calib(binary)
