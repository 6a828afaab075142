"""model.data.flip: flip twice is the identity; flipping the targets equals computing the targets of
the mirrored world (viewpoint, keypoint corners and u, boundaries, both views); the calib mirrors."""

from __future__ import annotations

import numpy as np

from geometry.boxes3d import corners_from_boxes, wrap_angle
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.kitti.labels import KittiObject
from model.data.flip import flip_calib, flip_sample, flip_targets
from model.targets import frame_targets

W, H = 1242, 375
CARS = [(-4.0, 12.0, 0.4), (3.0, 18.0, 2.2), (-1.0, 25.0, -1.3), (5.5, 30.0, -2.9), (0.5, 9.0, 1.0)]


def _labels(P2, cars):
    out = []
    for x, z, ry in cars:
        corners = corners_from_boxes(np.array([[x, 1.65, z]]), np.array([[1.5, 1.6, 3.9]]), np.array([ry]))[0]
        uvw = corners @ P2[:, :3].T + P2[:, 3]
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        box = (max(u.min(), 0), max(v.min(), 0), min(u.max(), W - 1), min(v.max(), H - 1))
        out.append(KittiObject("Car", 0.0, 0, 0.0, box, (1.5, 1.6, 3.9), (x, 1.65, z), ry))
    return out


def _targets():
    stereo = RectifiedStereo(KITTI_P2, KITTI_P3)
    return frame_targets(_labels(stereo.P2, CARS), stereo, (W, H))


def test_flip_twice_is_identity():
    rng = np.random.default_rng(0)
    sample = {"left": rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
              "right": rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
              "P2": KITTI_P2, "P3": KITTI_P3, "targets": _targets(), "frame_id": "000001"}
    once = flip_sample(sample)
    assert once["flipped"] and not np.array_equal(once["left"], sample["left"])
    np.testing.assert_array_equal(once["left"], sample["right"][:, ::-1])
    twice = flip_sample(once)
    assert not twice["flipped"] and twice["frame_id"] == "000001"
    np.testing.assert_array_equal(twice["left"], sample["left"])
    np.testing.assert_array_equal(twice["right"], sample["right"])
    np.testing.assert_allclose(twice["P2"], KITTI_P2, atol=1e-9)
    np.testing.assert_allclose(twice["P3"], KITTI_P3, atol=1e-9)
    for k, v in sample["targets"].items():
        if k.startswith("alpha"):
            np.testing.assert_allclose(wrap_angle(twice["targets"][k] - v), 0, atol=1e-5, err_msg=k)
        else:
            np.testing.assert_allclose(twice["targets"][k], v, atol=1e-3, err_msg=k)


def test_flipped_calib_is_a_rectified_pair_with_mirrored_principal_point():
    P2f, P3f = flip_calib(KITTI_P2, KITTI_P3, W)
    s, f = RectifiedStereo(KITTI_P2, KITTI_P3), RectifiedStereo(P2f, P3f)
    assert abs(f.cx - (W - 1 - s.cx)) < 1e-9
    assert abs(f.baseline_m - s.baseline_m) < 1e-3
    # a point's left pixel in the flipped pair is the mirror of its right pixel in the original pair
    xyz = np.array([[2.0, 1.0, 15.0], [-5.0, 0.5, 30.0]])
    mirrored = xyz * [-1, 1, 1]
    np.testing.assert_allclose(f.project_left(mirrored)[:, 0], W - 1 - s.project_right(xyz)[:, 0], atol=1e-9)
    np.testing.assert_allclose(f.project_right(mirrored)[:, 0], W - 1 - s.project_left(xyz)[:, 0], atol=1e-9)


def test_flipped_targets_equal_targets_of_the_mirrored_world():
    t = _targets()
    assert (t["keypoint_corner"] >= 0).sum() >= 3  # the check below covers real keypoints
    P2f, P3f = flip_calib(KITTI_P2, KITTI_P3, W)
    mirrored_cars = [(-x, z, float(wrap_angle(np.pi - ry))) for x, z, ry in CARS]
    expected = frame_targets(_labels(P2f, mirrored_cars), RectifiedStereo(P2f, P3f), (W, H))
    got = flip_targets(t, W)
    for k, rows in (("boxes_left", "boxes_left"), ("boxes_right", "boxes_left"),
                    ("projected_left", "projected_right"), ("projected_right", "projected_left")):
        np.testing.assert_allclose(got[k][:, 0::2], expected[k][:, 0::2], atol=2e-3, err_msg=k)
        # rows: both views keep the original left box's rows (the head shares v/h; a projected box
        # keeps its own view's rows); KITTI's P3 rows differ from P2's by about 0.2 px, so the
        # mirrored world's own rows are not compared
        np.testing.assert_allclose(got[k][:, 1::2], t[rows][:, 1::2], atol=1e-4, err_msg=k)
    for k in ("keypoint_u", "keypoint_u_right", "boundary_u", "boundary_u_right"):
        np.testing.assert_allclose(got[k], expected[k], atol=2e-3, err_msg=k)
    for k in ("keypoint_corner", "keypoint_corner_right", "labels"):
        np.testing.assert_array_equal(got[k], expected[k], err_msg=k)
    for k in ("alpha", "alpha_right"):
        np.testing.assert_allclose(wrap_angle(got[k] - expected[k]), 0, atol=1e-5, err_msg=k)
    # viewpoint mirrors: alpha' ~ pi - alpha (up to the baseline's parallax)
    assert np.all(np.abs(wrap_angle(got["alpha"] - (np.pi - t["alpha"]))) < 0.1)
