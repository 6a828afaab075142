"""model.targets: boxes, viewpoint, keypoints and ignored regions from hand-made labels and calib."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.boxes3d import corners_from_boxes
from geometry.calib import RectifiedStereo
from geometry.kitti.labels import KittiObject
from model.targets import frame_targets, scale_targets

FX, CX, CY, B = 700.0, 600.0, 180.0, 0.5
W, H = 1200, 360
STEREO = RectifiedStereo.from_intrinsics(FX, FX, CX, CY, B)


def _uv(xyz, right=False):
    x = xyz[..., 0] - (B if right else 0.0)
    return np.stack([FX * x / xyz[..., 2] + CX, FX * xyz[..., 1] / xyz[..., 2] + CY], axis=-1)


def _car(x, z, ry, typ="Car", hwl=(1.5, 1.6, 4.0)):
    """A label whose 2D box is the projected 3D box (clipped), as a perfect annotator would draw it."""
    corners = corners_from_boxes(np.array([[x, 1.6, z]]), np.array([hwl]), np.array([ry]))[0]
    uv = _uv(corners)
    box = (max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), W - 1), min(uv[:, 1].max(), H - 1))
    return KittiObject(typ, 0.0, 0, 0.0, tuple(float(v) for v in box), hwl, (x, 1.6, z), ry)


def test_right_box_is_the_p3_projection_with_left_rows():
    car = _car(2.0, 20.0, 0.3)
    t = frame_targets([car], STEREO, (W, H))
    corners = corners_from_boxes(np.array([car.location]), np.array([car.dimensions]), np.array([car.rotation_y]))[0]
    ur = _uv(corners, right=True)[:, 0]
    np.testing.assert_allclose(t["boxes_right"][0], [ur.min(), car.bbox[1], ur.max(), car.bbox[3]], rtol=1e-5)
    np.testing.assert_allclose(t["boxes_left"][0], car.bbox, rtol=1e-6)
    assert t["labels"].tolist() == [1] and t["labels"].dtype == np.int64
    np.testing.assert_allclose(t["dimensions"][0], car.dimensions)
    # camera frame = rect here (plain intrinsics): alpha = ry - atan2(x, z); right camera sits at x = +b
    assert t["alpha"][0] == pytest.approx(0.3 - np.arctan2(2.0, 20.0), abs=1e-6)
    assert t["alpha_right"][0] == pytest.approx(0.3 - np.arctan2(2.0 - B, 20.0), abs=1e-6)


def test_right_box_of_a_partly_visible_car_covers_the_same_part():
    car = _car(2.0, 20.0, 0.3)
    corners = corners_from_boxes(np.array([car.location]), np.array([car.dimensions]), np.array([car.rotation_y]))[0]
    ul, ur = _uv(corners)[:, 0], _uv(corners, right=True)[:, 0]
    # the annotator saw only the left 60 % (the rest hidden): the right box moves by each edge's disparity
    x1, y1, x2, y2 = car.bbox
    cut = KittiObject("Car", 0.0, 1, 0.0, (x1, y1, x1 + 0.6 * (x2 - x1), y2), car.dimensions, car.location,
                      car.rotation_y)
    t = frame_targets([cut], STEREO, (W, H))
    np.testing.assert_allclose(t["boxes_right"][0], [x1 + ur.min() - ul.min(), y1,
                                                     x1 + 0.6 * (x2 - x1) + ur.max() - ul.max(), y2], rtol=1e-5)
    bl, br = t["boxes_left"][0], t["boxes_right"][0]
    assert (bl[0] + bl[2]) / 2 > (br[0] + br[2]) / 2   # positive disparity


def test_projected_box_targets_are_the_clipped_3d_box_projections_in_each_view():
    """box_target="projected": both boxes are the 3D box's own projections (clipped to the image),
    whatever part the annotator saw; every other target is the label mode's. Every mode has those
    projections as ``projected_left/right``."""
    full = _car(2.0, 20.0, 0.3)
    x1, y1, x2, y2 = full.bbox
    cut = KittiObject("Car", 0.0, 1, 0.0, (x1 + 5, y1 + 2, x1 + 0.6 * (x2 - x1), y2 - 3), full.dimensions,
                      full.location, full.rotation_y)
    edge = _car(-9.0, 12.0, 1.0)   # leaves the image on the left
    labels = [cut, edge]
    t = frame_targets(labels, STEREO, (W, H), box_target="projected")
    base = frame_targets(labels, STEREO, (W, H))
    for k in base:
        if k not in ("boxes_left", "boxes_right"):
            np.testing.assert_array_equal(t[k], base[k], err_msg=k)
    for i, obj in enumerate(labels):
        corners = corners_from_boxes(np.array([obj.location]), np.array([obj.dimensions]), np.array([obj.rotation_y]))[0]
        uv, ur = _uv(corners), _uv(corners, right=True)[:, 0]
        v1, v2 = max(uv[:, 1].min(), 0), min(uv[:, 1].max(), H - 1)
        np.testing.assert_allclose(t["boxes_left"][i], [max(uv[:, 0].min(), 0), v1, min(uv[:, 0].max(), W - 1), v2],
                                   rtol=1e-5)
        np.testing.assert_allclose(t["boxes_right"][i], [max(ur.min(), 0), v1, min(ur.max(), W - 1), v2], rtol=1e-5)
    assert t["boxes_left"][1, 0] == 0 and t["boxes_right"][1, 0] == 0   # truncated: clipped, not mirrored
    assert not np.allclose(t["boxes_left"][0], base["boxes_left"][0])
    # the projections are also their own targets, in every mode (box_target="both" regresses them
    # beside the label boxes and is otherwise the label mode)
    both = frame_targets(labels, STEREO, (W, H), box_target="both")
    for side in ("left", "right"):
        np.testing.assert_array_equal(base[f"projected_{side}"], t[f"boxes_{side}"])
    for k in base:
        np.testing.assert_array_equal(both[k], base[k], err_msg=k)
    with pytest.raises(ValueError, match="box_target"):
        frame_targets(labels, STEREO, (W, H), box_target="amodal")


def test_perspective_keypoint_is_the_nearest_corner_inside_the_box():
    car = _car(3.0, 15.0, np.pi / 4)
    t = frame_targets([car], STEREO, (W, H))
    corners = corners_from_boxes(np.array([car.location]), np.array([car.dimensions]), np.array([car.rotation_y]))[0]
    nearest = int(np.argmin(np.linalg.norm(corners[:4], axis=1)))
    assert t["keypoint_corner"][0] == nearest
    u = _uv(corners[nearest])[0]
    assert t["keypoint_u"][0] == pytest.approx(u, rel=1e-6)
    assert car.bbox[0] + 1 < u < car.bbox[2] - 1


def test_head_on_car_has_no_perspective_keypoint():
    # heading straight away from the camera, centred: only the rear face is visible
    t = frame_targets([_car(0.0, 15.0, -np.pi / 2)], STEREO, (W, H))
    assert t["keypoint_corner"].tolist() == [-1]
    assert t["keypoint_u"].tolist() == [0.0]


def test_boundary_keypoints_exclude_columns_hidden_by_a_nearer_car():
    far = _car(0.0, 25.0, 0.0)
    near = _car(-1.2, 12.0, 0.0)
    t = frame_targets([far, near], STEREO, (W, H))
    b_far, b_near = t["boundary_u"]
    # near car is unoccluded: its boundaries are its box's first/last pixel columns
    assert b_near[0] == np.ceil(near.bbox[0]) and b_near[1] == np.floor(near.bbox[2])
    # the far car's left part hides behind the near car: visible from the first column right of it
    assert near.bbox[0] < far.bbox[0] < near.bbox[2] < far.bbox[2]
    assert b_far[0] == np.floor(near.bbox[2]) + 1
    assert b_far[1] == np.floor(far.bbox[2])


def test_van_dontcare_and_unusable_cars_become_ignored_regions():
    car = _car(2.0, 20.0, 0.3)
    van = _car(-4.0, 18.0, 0.0, typ="Van", hwl=(2.2, 1.9, 5.0))
    ped = _car(6.0, 14.0, 0.0, typ="Pedestrian", hwl=(1.7, 0.6, 0.8))
    small = _car(8.0, 58.0, 0.0)           # about 18 px high
    behind = KittiObject("Car", 0.0, 0, 0.0, (0.0, 0.0, 10.0, 10.0), (1.5, 1.6, 4.0), (0.0, 1.6, 0.5), 0.0)
    dc = KittiObject("DontCare", -1, -1, -10, (900.0, 150.0, 950.0, 180.0), (-1, -1, -1), (-1000, -1000, -1000), -10)
    t = frame_targets([car, van, ped, small, behind, dc], STEREO, (W, H), min_height_px=25.0)
    assert len(t["boxes_left"]) == 1
    np.testing.assert_allclose(t["boxes_left"][0], car.bbox, rtol=1e-6)
    ignored = {tuple(np.round(b, 3)) for b in t["ignore_left"]}
    expected = {tuple(np.round(np.array(o.bbox, np.float32), 3)) for o in (van, small, behind, dc)}
    assert ignored == expected
    assert len(t["ignore_right"]) == len(t["ignore_left"])


def test_frame_without_usable_object_has_no_targets():
    dc = KittiObject("DontCare", -1, -1, -10, (900.0, 150.0, 950.0, 180.0), (-1, -1, -1), (-1000, -1000, -1000), -10)
    t = frame_targets([dc, _car(5.0, 14.0, 0.0, typ="Pedestrian")], STEREO, (W, H))
    assert len(t["labels"]) == 0 and t["boxes_left"].shape == (0, 4)
    assert len(t["ignore_left"]) == 1


def test_scale_targets_scales_pixels_only():
    t = frame_targets([_car(2.0, 20.0, 0.3)], STEREO, (W, H))
    s = scale_targets(t, 0.5, 0.25)
    np.testing.assert_allclose(s["boxes_left"], t["boxes_left"] * [0.5, 0.25, 0.5, 0.25], rtol=1e-6)
    np.testing.assert_allclose(s["boundary_u"], t["boundary_u"] * 0.5, rtol=1e-6)
    np.testing.assert_allclose(s["keypoint_u"], t["keypoint_u"] * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(s["dimensions"], t["dimensions"])
    np.testing.assert_array_equal(s["alpha"], t["alpha"])
